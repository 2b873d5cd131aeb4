"""torchgait."""
