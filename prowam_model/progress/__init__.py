"""Stage 1: SS-DTPE, its losses, windows, trainer and evaluator."""
