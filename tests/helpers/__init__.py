"""Test-only factories and helpers (not installed; the benchmarks import them from the repo root).

    factories         synthetic twins on disk and damaged copies of them (readers, manifest checks)
    soup_factory      small soups of known values: real shards and soup.json (loader tests)
    build_helpers     an in-memory ``fake`` source, a two-dataset manifest, numpy references (build tests)
    pretrain_helpers  a two-space soup and subprocess runs of flower_train.pretrain (end-to-end tests)
    model_factories   action spaces, statistics and batches (model tests and benchmarks)

Shared, built-once data (the demo twins, a tiny policy, ...) are fixtures in tests/conftest.py.
"""
