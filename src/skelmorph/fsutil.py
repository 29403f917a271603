"""All-or-nothing output folders: write into a hidden sibling, then rename."""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from .model import TemplateError


@contextmanager
def atomic_directory(out: str | Path, *, marker: str) -> Iterator[Path]:
    """Yield a temporary folder that replaces ``out`` only if the block succeeds.

    ``out`` may exist only if it is empty or holds ``marker`` (a file of an earlier
    output of the same kind): a folder of other data is never overwritten. On any error
    the temporary folder is removed and ``out`` is left as it was.
    """
    out = Path(out)
    if out.exists() and (not out.is_dir() or (any(out.iterdir())
                                              and not (out / marker).exists())):
        raise TemplateError(
            f"{out} exists and is not an earlier skelmorph output (no {marker}): "
            "choose another path"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        yield tmp
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def to_jsonable(obj):
    """``obj`` with numpy arrays/scalars and paths turned into JSON types.

    Non-finite floats become the strings ``"inf"``, ``"-inf"``, ``"nan"`` (strict JSON
    has no such numbers); mapping keys become strings.
    """
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, float) and not np.isfinite(obj):
        return str(obj)
    return obj
