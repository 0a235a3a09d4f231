"""toch: refine noisy hand-object interaction sequences (TOCH, ECCV 2022) from Python.

The bindings of toch-rs: every computation is the Rust crates' own, so results equal the
``toch-cli`` binary's bit for bit. Arrays are numpy float64 (float32 is accepted and
converted), in metres unless a name says otherwise.

    >>> import toch
    >>> hand = toch.HandModel.builtin()
    >>> verts, joints = hand.forward()          # the rest pose, one frame
    >>> verts.shape
    (1, 1159, 3)
"""

from ._toch import (
    FileFormatError,
    FitError,
    GeometryError,
    HandModel,
    HandModelError,
    InvalidInputError,
    Mesh,
    NetworkError,
    Sequence,
    TochError,
    __version__,
    evaluate,
    export_glb,
    field,
    fit,
    refine,
    transfer,
)

__all__ = [
    "HandModel",
    "Mesh",
    "Sequence",
    "field",
    "refine",
    "transfer",
    "fit",
    "evaluate",
    "export_glb",
    "TochError",
    "FileFormatError",
    "InvalidInputError",
    "HandModelError",
    "GeometryError",
    "NetworkError",
    "FitError",
    "__version__",
]
