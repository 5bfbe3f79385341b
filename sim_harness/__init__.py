"""The simulator harness (sim-harness): the product (companion) never imports it."""

import companion  # noqa: F401  (first: it sets OpenBLAS to one thread before numpy loads)
