"""sir_pyg: SIR (Structured Image Representations for explainable robot learning) on PyG."""

__version__ = "0.1.0"
