"""The PyTorch side of vfjax."""
