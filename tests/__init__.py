"""The test suite, a package so that its helpers import as ``tests.helpers.*`` from the repo root (pytest
puts the root on sys.path: the first folder above tests/ without an ``__init__.py``)."""
