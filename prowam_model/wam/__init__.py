"""Stage 2: the joint WAM with HPIM (MoT, flow, latents), its data, trainer, evaluator and online policy."""
