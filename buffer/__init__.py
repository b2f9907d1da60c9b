"""The initial-state buffer: visited states, ISB strategies, device k-means, the contrastive projection."""
