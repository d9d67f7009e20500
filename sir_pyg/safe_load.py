"""Loading torch files without running code stored in them.

``torch.load(weights_only=False)`` unpickles arbitrary objects, so a checkpoint from
anywhere can execute code on the machine that loads it. Every file the package reads
back (policy checkpoints, encoder checkpoints, scene-graph caches) goes through
:func:`load_torch_file`, which uses ``weights_only=True`` and refuses a file that needs
more, naming the file, the first object torch refused and the explicit opt-in.
"""

from __future__ import annotations

import os
import pickle
import re
from typing import Any

import torch

__all__ = ["UntrustedFileError", "load_torch_file"]

_GLOBAL_RE = re.compile(r"Unsupported global: GLOBAL ([\w.]+)")


class UntrustedFileError(ValueError):
    """A torch file that holds pickled objects beyond tensors and plain containers."""


def load_torch_file(
    path: str | os.PathLike[str],
    *,
    what: str = "file",
    trust: bool = False,
    trust_flag: str = "trust_checkpoint=True",
    map_location: Any = "cpu",
) -> Any:
    """``torch.load(path, weights_only=True)`` with errors that name the file.

    Args:
        path: the file.
        what: what the file is, for messages (``"policy checkpoint"``). (default: ``"file"``)
        trust: load with ``weights_only=False`` when the restricted load refuses the file:
            runs whatever code the file's pickles name. Only for files from a trusted
            source. (default: ``False``)
        trust_flag: how the caller's user opts in, quoted in the refusal.
            (default: ``"trust_checkpoint=True"``)
        map_location: as :func:`torch.load`. (default: ``"cpu"``)

    Raises:
        FileNotFoundError: ``path`` does not exist.
        IsADirectoryError: ``path`` is a directory.
        UntrustedFileError: the file holds objects that ``weights_only=True`` does not
            load (the message names the first one and ``trust_flag``).
        ValueError: the file is not a torch file, or is truncated or corrupt.
    """
    name = os.fspath(path)
    if not os.path.exists(name):
        raise FileNotFoundError(f"{what} {name!r} does not exist")
    if os.path.isdir(name):
        raise IsADirectoryError(f"{what} {name!r} is a directory, not a file")
    try:
        return torch.load(name, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        if trust:
            return torch.load(name, map_location=map_location, weights_only=False)
        found = _GLOBAL_RE.search(str(err))
        named = f" (first: {found.group(1)})" if found else ""
        raise UntrustedFileError(
            f"{what} {name!r} holds pickled Python objects{named} that loading it would "
            f"construct, which can run arbitrary code; it was refused. Only if the file "
            f"comes from a source you trust, load it with {trust_flag}."
        ) from None
    except (RuntimeError, EOFError, OSError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(
            f"{what} {name!r} is not a readable torch file (truncated or corrupt?): {first}"
        ) from err
