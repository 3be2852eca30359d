"""The EfficientDet-style detector: backbone, BiFPN, heads, anchors, losses, decoding."""
