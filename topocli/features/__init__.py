"""Backbones (EfficientNet-Lite0 pretrained, ResNet-18/50, VGG16), multi-level features + PCA,
and the on-disk feature cache shared by every backend."""
