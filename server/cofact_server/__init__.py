"""CofactVLA server side: the model (pi0.5 + counterfactual branch, OPG, CCR), checkpoints and serving."""
