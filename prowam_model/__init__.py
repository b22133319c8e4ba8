"""prowam_model: the SS-DTPE progress encoder (stage 1) and, later, the joint WAM with HPIM.

text.py (tokenizers, frozen text features), ss_dtpe.py (the encoder), losses.py (L_sem,
L_ord, L_temp), data.py (episodes and truncated-backprop windows), train_progress.py,
eval_progress.py, checkpoint.py (safetensors + JSON, never pickle).
"""
