"""CLI command modules, one per area; each exposes ``register(app, bench_app)``."""
