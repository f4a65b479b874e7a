"""The torch-only core: the problem, the model, post-processing, data and training.

Nothing in here imports FastAPI, the settings or the model store; the shell (runtime, API,
jobs, benchmarks, CLI) calls down into it, never the reverse (docs/ARCHITECTURE.md).
"""
