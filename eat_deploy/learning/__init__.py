"""Training, evaluation and reporting of the multi-embodiment policies (EAT, EABC, Transformer)."""
