"""keydance studio: a local web page to pick keys, set the controls and watch the dance.

``keydance studio [CLIP ...] [--checkpoint CK]`` serves it (``keydance.cli.studio``). The parts:

- ``keydance.studio.project``: the edit as data (keys on a timeline, each segment's controls,
  the checkpoint, the variants), the JSON project file's schema and its checks;
- ``keydance.studio.engine``: the segment cache; turns a project into one
  ``keydance.synthesize`` call per changed segment and stitches the dance, from
  ``keydance.studio.clips`` (clips and uploads, reads kept under the folders named on the command
  line), ``keydance.studio.checkpoints``, ``keydance.studio.paths`` (mirrored poses, the "keys"
  and drawn paths), ``keydance.studio.segment`` (one segment's call) and
  ``keydance.studio.dance`` (the stitched dance, its JSON and its export);
- ``keydance.studio.server``: the FastAPI application (JSON endpoints, jobs with progress,
  uploads, exports, the page in ``static/``).

Needs the ``studio`` extra (``pip install 'keydance[studio]'``): FastAPI and uvicorn.
"""

from __future__ import annotations


def create_app(*args, **kwargs):
    """See :func:`keydance.studio.server.create_app` (imported lazily: it needs FastAPI)."""
    from keydance.studio.server import create_app as _create_app

    return _create_app(*args, **kwargs)
