"""Writing a run's directory: ``run.json``, ``run.png``, ``episode.gif`` — one atomic set."""

from __future__ import annotations

from pathlib import Path

from ofdr.results.atomic import write_set
from ofdr.results.files import _fail, _json_bytes
from ofdr.run.core import RunResult

#: The files ``ofdr run --out DIR`` writes.
RUN_FILES = ("run.json", "run.png", "episode.gif")


def write_run(result: RunResult, out_dir: str | Path, figure: bool = True,
              stride: int | None = None) -> list[Path]:
    """Write ``run.json`` and (with ``figure``) ``run.png`` and ``episode.gif`` into ``out_dir``.

    The files are written as one set (temporary files renamed into place under a lock, see
    :func:`ofdr.results.atomic.write_set`); ``run.json`` last. Figures of an earlier run that this
    write does not produce are removed. The animation is written when an episode was traced.

    Raises
    ------
    OutputError
    """
    out_dir = Path(out_dir)
    files: dict[str, bytes] = {}
    if figure and result.episodes:
        # lazy: matplotlib, for the figures only (figure=True)
        from ofdr.plotting import render
        from ofdr.run.figures import episode_gif_bytes, run_figure

        files["run.png"] = render(run_figure(result), "png", result.run_id)
        if result.traced is not None:
            files["episode.gif"] = episode_gif_bytes(result, stride)
    doc = result.to_dict()
    traced = result.traced
    doc["animated_episode"] = None if traced is None or "episode.gif" not in files else traced.index
    files["run.json"] = _json_bytes(doc, out_dir / "run.json")
    try:
        return write_set(out_dir, files, RUN_FILES)
    except OSError as err:
        raise _fail(out_dir, err) from None
