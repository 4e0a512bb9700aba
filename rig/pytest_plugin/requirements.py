"""The requirement catalogue that ``@pytest.mark.req`` and ``--rig-req`` accept: ids, rules,
spec values and the section of the robot's network-architecture document each comes from.

The rules are data (``catalogue.toml`` beside this module, shipped as package data so an
installed rig finds it); a team adds its own ids in a second TOML file of the same shape, named
with ``--rig-requirements`` or the ``rig_requirements`` ini value. It knows nothing of tests,
targets or rendering.
"""

from __future__ import annotations

import json
import re
import tomllib
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path
from typing import Any

ID_PATTERN = re.compile(r"^[A-Z][A-Z0-9]*(-[A-Z0-9]+)+$")
FIELDS = {"id", "rule", "section", "spec", "tolerance", "unit"}


class CatalogueError(ValueError):
    """A catalogue file that cannot be used; the message is one line naming file and entry."""


@dataclass(frozen=True)
class Requirement:
    id: str
    rule: str
    section: str
    spec: float | None = None
    tolerance: float | None = None
    unit: str | None = None
    source: str = "built-in catalogue.toml"  # which catalogue file defined it

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Catalogue:
    requirements: dict[str, Requirement]

    def unknown(self, ids: list[str]) -> list[str]:
        return [i for i in ids if i not in self.requirements]

    @property
    def ids(self) -> list[str]:
        return list(self.requirements)

    def timing_specs_ms(self) -> dict[str, float]:
        return {r.id: r.spec for r in self.requirements.values()
                if r.unit == "ms" and r.spec is not None}

    def write(self, path: Path) -> None:
        """Save as JSON beside a run's records, so the report renders the same catalogue."""
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps([r.to_json() for r in self.requirements.values()], indent=1))

    @classmethod
    def read(cls, path: Path) -> Catalogue:
        return cls({d["id"]: Requirement(**d) for d in json.loads(path.read_text())})


def _number(value: Any, where: str, name: str) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise CatalogueError(f"{where}: {name} must be a number, not {value!r}")
    return float(value)


def parse(text: str, source: str) -> list[Requirement]:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CatalogueError(f"{source}: not valid TOML: {exc}") from None
    entries = doc.get("requirement")
    if not isinstance(entries, list) or set(doc) - {"requirement"}:
        raise CatalogueError(f"{source}: expected only [[requirement]] tables")
    out: list[Requirement] = []
    for n, entry in enumerate(entries, 1):
        where = f"{source}: requirement #{n}"
        extra = set(entry) - FIELDS
        if extra:
            raise CatalogueError(f"{where}: unknown field(s) {', '.join(sorted(extra))}")
        rid = entry.get("id")
        if not isinstance(rid, str) or not ID_PATTERN.match(rid):
            raise CatalogueError(f"{where}: id must look like ABC-DEF, not {rid!r}")
        where = f"{source}: {rid}"
        for name in ("rule", "section"):
            if not isinstance(entry.get(name), str) or not entry[name].strip():
                raise CatalogueError(f"{where}: {name} is required (a non-empty string)")
        spec = _number(entry.get("spec"), where, "spec")
        tol = _number(entry.get("tolerance"), where, "tolerance")
        unit = entry.get("unit")
        if unit is not None and not isinstance(unit, str):
            raise CatalogueError(f"{where}: unit must be a string")
        if (spec is not None or tol is not None) and not unit:
            raise CatalogueError(f"{where}: a spec or tolerance needs a unit")
        if tol is not None and (spec is None or tol < 0):
            raise CatalogueError(f"{where}: tolerance needs a spec and must be >= 0")
        out.append(Requirement(rid, entry["rule"].strip(), entry["section"].strip(),
                               spec, tol, unit, source))
    return out


def load(extra: list[Path] | None = None) -> Catalogue:
    """The built-in catalogue plus the teams' files, in order; an id defined twice (within or
    across files) is an error, so a team file adds rules and never rewrites one."""
    text = resources.files("rig.pytest_plugin").joinpath("catalogue.toml").read_text()
    found: dict[str, Requirement] = {}
    sources = [(text, "built-in catalogue.toml")]
    for path in extra or []:
        try:
            sources.append((Path(path).read_text(), str(path)))
        except OSError as exc:
            raise CatalogueError(f"{path}: cannot read the requirements file: "
                                 f"{exc.strerror or exc}") from None
    for body, source in sources:
        for req in parse(body, source):
            if req.id in found:
                raise CatalogueError(f"{source}: {req.id} is already defined in "
                                     f"{found[req.id].source}")
            found[req.id] = req
    return Catalogue(found)


BUILT_IN = load()
# The built-in ids and rules, for callers that need no team file (the mutation check).
REQUIREMENTS: dict[str, str] = {r.id: r.rule for r in BUILT_IN.requirements.values()}
TIMING_SPECS_MS: dict[str, float] = BUILT_IN.timing_specs_ms()


def unknown(ids: list[str]) -> list[str]:
    return BUILT_IN.unknown(ids)
