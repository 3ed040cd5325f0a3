"""The formats layer: every contract the JAX core and the PyTorch side share, each defined once.

Imports only the standard library, numpy, pyarrow, tensorstore and msgpack: no jax, no torch
(tests/test_layering.py checks it). A policy client installs this and nothing heavier.
"""
