"""hodt: hybrid offline-online multi-agent decision transformers for wireless networks."""

__version__ = "0.1.0"
