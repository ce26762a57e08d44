"""keydance: diverse dance synthesis between keyframes (Pan, Wang, Bai, Dai, PG 2021)."""

__version__ = "0.1.0"


def synthesize(*args, **kwargs):
    """See :func:`keydance.synthesis.pipeline.synthesize` (imported lazily: it needs torch)."""
    from keydance.synthesis.pipeline import synthesize as _synthesize

    return _synthesize(*args, **kwargs)
