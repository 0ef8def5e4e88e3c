"""meshup_nb: MeshUp (Blended Score Distillation mesh deformation) for Jupyter and the command line."""
__version__ = "0.1.0"
