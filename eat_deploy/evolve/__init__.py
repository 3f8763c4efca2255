"""Morphology evolution: Bayesian optimisation of the body with the policy fixed (``eat-deploy evolve``).

Pure logic (no terminal): :mod:`.optimizer` (search space over the parts catalogue, scikit-optimize
GP), :mod:`.journal` (append-only JSONL session journal), :mod:`.session` (one evolution session:
suggest, build, result, undo, skip, resume), :mod:`.trial` (the twin trial on the step terrain),
:mod:`.report` (tables, convergence plot, report).  :mod:`.wizard` is the thin operator UI.
"""
