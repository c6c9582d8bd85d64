"""BLENDS learning: features, transformer network, differentiable fusion, loss, training."""
