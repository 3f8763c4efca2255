"""Datasets for training EAT: the expert trajectory format and its reader."""
