"""Training PinNet: pair sets of overlapping scans, augmentation, losses and the loop."""
