"""AdaGeoVLN: streaming vision-language navigation with hierarchical geometry fusion and
navigation-aware retention of the geometry model's global-attention KV memory."""

__version__ = "0.1.0"
