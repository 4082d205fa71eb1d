"""Student side: rollouts, divergences and masks, the training loop."""
