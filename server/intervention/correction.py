"""Which action dims a person corrects: one named type from the click to the recorded channel.

A person holding a robot that runs a policy drives the dims of their CorrectionMask and the
policy keeps the rest (`blend`). A robot driven by a person alone has every dim theirs; one a
policy or a stop drives, none. Each tick's mask is recorded (InterventionMask.mask), and the
training reader makes its loss mask from it (datastore/loss_mask.py).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from server.protocol.layout import ACTION_DIM
from server.protocol.refusals import ControlError


@dataclass(frozen=True, eq=False)
class CorrectionMask:
    flags: np.ndarray  # (ACTION_DIM,) bool, read-only: True where the person drives that dim

    def __post_init__(self) -> None:
        flags = np.array(self.flags, dtype=bool)  # a private copy
        if flags.shape != (ACTION_DIM,):
            raise ValueError(f"a correction mask has {ACTION_DIM} flags, not {flags.shape}")
        flags.flags.writeable = False
        object.__setattr__(self, "flags", flags)

    @classmethod
    def every_dim(cls) -> CorrectionMask:
        return cls(np.ones(ACTION_DIM, dtype=bool))

    @classmethod
    def no_dim(cls) -> CorrectionMask:
        return cls(np.zeros(ACTION_DIM, dtype=bool))

    @classmethod
    def of_dims(cls, dims: Iterable[int]) -> CorrectionMask:
        """The person's choice (a click in the Intervention panel, an API request's dims)."""
        chosen = list(dims)
        if not chosen or any(not 0 <= d < ACTION_DIM for d in chosen):
            raise ControlError("invalid", f"correction dims must be a non-empty subset of 0..{ACTION_DIM - 1}")
        flags = np.zeros(ACTION_DIM, dtype=bool)
        flags[chosen] = True
        return cls(flags)

    @property
    def dims(self) -> list[int]:
        return [int(d) for d in np.flatnonzero(self.flags)]

    def csv(self) -> str:
        """The dims as events carry them: "0,1,2"."""
        return ",".join(map(str, self.dims))

    def blend(self, person: np.ndarray, policy: np.ndarray) -> np.ndarray:
        """The person's action on the corrected dims, the policy's elsewhere."""
        return np.where(self.flags, person, policy)

    def tolist(self) -> list[bool]:
        """As recorded (InterventionMask.mask)."""
        return self.flags.tolist()

    def any(self) -> bool:
        return bool(self.flags.any())

    def all(self) -> bool:
        return bool(self.flags.all())

    def __array__(self, dtype: np.dtype | None = None, copy: bool | None = None) -> np.ndarray:
        return self.flags.astype(dtype or bool)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, CorrectionMask) and bool(np.array_equal(self.flags, other.flags))

    def __hash__(self) -> int:
        return hash(self.flags.tobytes())
