"""Type stubs of the `toch` package (the Rust extension `toch._toch`)."""

import os
from typing import Any, Optional, Tuple, Union

import numpy as np
import numpy.typing as npt

__version__: str

_Path = Union[str, "os.PathLike[str]"]
_ArrayLike = npt.ArrayLike
_F64 = npt.NDArray[np.float64]

class TochError(Exception): ...
class FileFormatError(TochError): ...
class InvalidInputError(TochError): ...
class HandModelError(TochError): ...
class GeometryError(TochError): ...
class NetworkError(TochError): ...
class FitError(TochError): ...

class HandModel:
    """A MANO-structured hand model: the built-in open hand, or a MANO `.pkl` / `.npz`."""

    @staticmethod
    def builtin(side: str = "right") -> "HandModel": ...
    @staticmethod
    def load(path: _Path, side: Optional[str] = None) -> "HandModel": ...
    def forward(
        self,
        global_orient: Optional[_ArrayLike] = None,
        hand_pose: Optional[_ArrayLike] = None,
        betas: Optional[_ArrayLike] = None,
        transl: Optional[_ArrayLike] = None,
        pca: bool = False,
        mean: str = "flat",
    ) -> Tuple[_F64, _F64]:
        """Vertices (B, V, 3) and joints (B, J, 3), float64 metres."""
    @property
    def faces(self) -> npt.NDArray[np.int64]: ...
    @property
    def name(self) -> str: ...
    @property
    def side(self) -> str: ...
    @property
    def num_vertices(self) -> int: ...
    @property
    def num_joints(self) -> int: ...
    @property
    def num_betas(self) -> int: ...
    @property
    def num_pca_components(self) -> int: ...
    @property
    def fingertips(self) -> list[int]: ...
    @property
    def parents(self) -> list[int]: ...

class Mesh:
    """A triangle mesh in metres."""

    def __init__(self, vertices: _ArrayLike, faces: _ArrayLike) -> None: ...
    @staticmethod
    def load(path: _Path) -> "Mesh": ...
    @property
    def vertices(self) -> _F64: ...
    @property
    def faces(self) -> npt.NDArray[np.int64]: ...
    def report(self) -> dict[str, Any]: ...

class Sequence:
    """A hand-object interaction sequence (docs/FORMATS.md)."""

    @staticmethod
    def load(path: _Path) -> "Sequence": ...
    @staticmethod
    def from_arrays(**arrays: Any) -> "Sequence": ...
    def to_arrays(self) -> dict[str, Any]: ...
    def save(self, path: _Path) -> None: ...
    @property
    def side(self) -> str: ...
    @property
    def fps(self) -> float: ...
    def __len__(self) -> int: ...

def field(
    object: Mesh,
    sequence: Sequence,
    points: int = 2000,
    seed: int = 0,
    hand_model: Optional[HandModel] = None,
) -> dict[str, Any]: ...
def refine(
    sequence: Sequence,
    object: Mesh,
    checkpoint: Optional[_Path] = None,
    hand_model: Optional[HandModel] = None,
    denoiser: str = "network",
    points: int = 2000,
    corr_weight: Optional[float] = None,
    max_distance_mm: Optional[float] = None,
    hold: bool = True,
    penetration_weight: Optional[float] = None,
    contact_weight: Optional[float] = None,
    confidence: bool = False,
    new_contacts: bool = False,
) -> Tuple[Sequence, dict[str, Any]]: ...
def transfer(
    sequence: Sequence,
    source: Mesh,
    target: Mesh,
    checkpoint: Optional[_Path] = None,
    hand_model: Optional[HandModel] = None,
    points: int = 2000,
) -> Tuple[Sequence, dict[str, Any]]: ...
def fit(
    field: dict[str, Any],
    init: Sequence,
    hand_model: Optional[HandModel] = None,
    stages: Tuple[int, int] = (30, 800),
    tolerance_mm: float = 0.003,
) -> Tuple[Sequence, dict[str, Any]]: ...
def evaluate(
    object: Mesh,
    pred: Sequence,
    gt: Sequence,
    hand_model: Optional[HandModel] = None,
) -> dict[str, Any]: ...
def export_glb(
    object: Mesh,
    sequence: Sequence,
    path: _Path,
    compare: list[Sequence] = ...,
    names: Optional[list[str]] = None,
    side_by_side: bool = False,
    hand_meshes: bool = False,
    hand_model: Optional[HandModel] = None,
) -> None: ...
