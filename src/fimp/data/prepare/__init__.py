"""Preparation of raw datasets into the scene cache, and ``inspect`` summaries.

* :mod:`.split`: :func:`prepare` (one split of any source, parallel and resumable);
* :mod:`.runner`: the shard runner shared with ``fimp data sim`` (output lock, write probe,
  worker pool that takes its children down on SIGTERM/SIGINT);
* :mod:`.inspect`: :func:`inspect_path`, :func:`format_summary`;
* :mod:`.stats`: :class:`SceneStats`.

Sources (which files, how to read them) live in :mod:`fimp.data.sources`.
"""

from fimp.data.errors import DataFileError, OutputLockedError, PrepareError
from fimp.data.prepare.inspect import format_summary, inspect_path
from fimp.data.prepare.split import PrepareOptions, list_files, load_file, prepare
from fimp.data.prepare.stats import SceneStats

__all__ = [
    "DataFileError",
    "OutputLockedError",
    "PrepareError",
    "PrepareOptions",
    "SceneStats",
    "list_files",
    "load_file",
    "prepare",
    "inspect_path",
    "format_summary",
]
