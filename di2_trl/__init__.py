"""di2-trl: Depth Information Injection (DI²) for pre-trained RGB robot policies, on TorchRL."""

__version__ = "0.1.0"
