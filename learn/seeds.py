"""Seeds derived from a study seed: the tuner and its sampler draw every random number from one, so
that a trial re-runs exactly (``twincell tune --replay``) and no state is carried between trials."""

from __future__ import annotations

import numpy as np

__all__ = ["derived_seed"]


def derived_seed(seed: int, *path: int) -> int:
    """A 31-bit seed for (study seed, iteration, stage, ...), independent across paths."""
    return int(np.random.SeedSequence([seed, *path]).generate_state(1)[0] & 0x7FFFFFFF)
