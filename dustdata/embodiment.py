"""Embodiment: what a robot observes and commands, built from a validated spec."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import schemas


@dataclass(frozen=True)
class Embodiment:
    spec: dict

    @classmethod
    def resolve(cls, name_or_path: "str | Path | Embodiment") -> "Embodiment":
        """A registered name, a path to an embodiment JSON file, or an Embodiment."""
        if isinstance(name_or_path, Embodiment):
            return name_or_path
        return cls(schemas.embodiment_spec(name_or_path))

    @classmethod
    def from_spec(cls, spec: dict, where: str = "embodiment") -> "Embodiment":
        schemas.validate(spec, "embodiment", where)
        return cls(spec)

    @property
    def name(self) -> str:
        return self.spec["name"]

    @property
    def id(self) -> int:
        return self.spec["id"]

    @property
    def state_dim(self) -> int:
        return sum(f["dim"] for f in self.spec["state"])

    @property
    def action_dim(self) -> int:
        return sum(f["dim"] for f in self.spec["action"] or [])

    @property
    def has_action(self) -> bool:
        return self.spec["action"] is not None

    @property
    def cameras(self) -> list[str]:
        return list(self.spec["cameras"])

    @property
    def rate_hz(self) -> float:
        return float(self.spec["rate_hz"])

    @property
    def k(self) -> int:
        return int(self.spec["k"])

    def dim_names(self, which: str) -> list[str]:
        """One name per dimension of 'state' or 'action' (field.name[i] where the spec gives none)."""
        names = []
        for f in self.spec[which] or []:
            given = f.get("names") or []
            names += given if len(given) == f["dim"] else [f"{f['name']}[{i}]" for i in range(f["dim"])]
        return names

    def norm_modes(self, which: str) -> list[str]:
        """The normalization mode of every dimension of 'state' or 'action'."""
        return [f["norm"] for f in self.spec[which] or [] for _ in range(f["dim"])]

    def relative_index(self) -> list[int]:
        """For each action dim, the state dim it is relative to in the `relative` action frame, or -1.

        An absolute, non-binary action field pairs with the state field of the same name, kind and dim
        (a TCP target with the TCP, a joint target with the joint); binary commands (a gripper) and
        fields without such a state stay absolute."""
        starts, at = {}, 0
        for f in self.spec["state"]:
            starts[(f["name"], f["dim"], f.get("kind"))] = at
            at += f["dim"]
        out = []
        for f in self.spec["action"] or []:
            base = starts.get((f["name"], f["dim"], f.get("kind")))
            pairs = base is not None and f.get("kind") == "absolute" and f["norm"] != "binary"
            out += [base + i if pairs else -1 for i in range(f["dim"])]
        return out

