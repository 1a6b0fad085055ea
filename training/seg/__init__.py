"""Training and evaluation of the segmentation U-Net (thesis §3.3.1, §3.4.2)."""
