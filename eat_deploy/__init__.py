"""eat-deploy: the Embodiment-aware Transformer on the MIT Mini Cheetah and its twin."""

__version__ = "0.1.0"
