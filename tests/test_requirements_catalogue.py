"""The requirement catalogue is data: the built-in TOML names every rule's source section, a
team file adds ids without code (option or ini), and a bad file, a duplicate id or an unknown
marker id is a one-line usage error."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from rig.pytest_plugin.requirements import BUILT_IN, REQUIREMENTS, CatalogueError, load, parse

ROOT = Path(__file__).resolve().parents[1]
TEAM = """
[[requirement]]
id = "TEAM-BEEP"
rule = "The buzzer sounds within 200 ms of an E-stop."
section = "team addition: buzzer"
spec = 200
tolerance = 20
unit = "ms"
"""


def _pytest(tmp: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider",
                           "-p", "no:labgrid",
                           "--rootdir", str(tmp), *args], cwd=tmp, capture_output=True,
                          text=True, timeout=120)


def test_built_in_catalogue_has_every_rule_with_its_section_and_specs() -> None:
    assert len(REQUIREMENTS) == 17 and "SAFE-ESTOP" in REQUIREMENTS
    for req in BUILT_IN.requirements.values():
        assert req.rule and req.section and req.source == "built-in catalogue.toml"
        if req.spec is not None:
            assert req.unit
    estop = BUILT_IN.requirements["SAFE-ESTOP"]
    assert (estop.spec, estop.tolerance, estop.unit) == (50.0, 10.0, "ms")
    assert BUILT_IN.timing_specs_ms()["SAFE-WATCHDOG"] == 1000.0


def test_docs_describe_every_built_in_id() -> None:
    doc = (ROOT / "docs" / "requirements.md").read_text()
    for rid, req in BUILT_IN.requirements.items():
        assert f"`{rid}`" in doc, rid
        assert req.section.split(",")[0] in doc, (rid, req.section)


def test_nothing_in_the_catalogue_points_outside_the_repository() -> None:
    text = (ROOT / "rig" / "pytest_plugin" / "catalogue.toml").read_text()
    assert "../" not in text and "DESIGN.md" not in text and "/shared" not in text


def test_a_team_file_adds_ids_and_cannot_redefine_one(tmp_path: Path) -> None:
    team = tmp_path / "team.toml"
    team.write_text(TEAM)
    cat = load([team])
    assert cat.requirements["TEAM-BEEP"].source == str(team)
    assert set(cat.requirements) == set(REQUIREMENTS) | {"TEAM-BEEP"}
    team.write_text(TEAM.replace("TEAM-BEEP", "SAFE-ESTOP"))
    with pytest.raises(CatalogueError, match=r"SAFE-ESTOP is already defined in built-in"):
        load([team])


@pytest.mark.parametrize(("body", "message"), [
    ("[[requirement]]\nid = 'x'\nrule = 'r'\nsection = 's'\n", "id must look like"),
    ("[[requirement]]\nid = 'A-B'\nsection = 's'\n", "rule is required"),
    ("[[requirement]]\nid = 'A-B'\nrule = 'r'\nsection = 's'\nspec = 3\n", "needs a unit"),
    ("[[requirement]]\nid = 'A-B'\nrule = 'r'\nsection = 's'\nspec = 'fast'\nunit = 'ms'\n",
     "spec must be a number"),
    ("[[requirement]]\nid = 'A-B'\nrule = 'r'\nsection = 's'\nowner = 'me'\n", "unknown field"),
    ("[[requirement]\n", "not valid TOML"),
])
def test_bad_entries_are_refused_naming_file_and_entry(body: str, message: str) -> None:
    with pytest.raises(CatalogueError, match=message) as err:
        parse(body, "team.toml")
    assert str(err.value).startswith("team.toml") and "\n" not in str(err.value)


def test_a_marker_of_a_team_id_runs_with_the_option_or_the_ini_value(tmp_path: Path) -> None:
    (tmp_path / "team.toml").write_text(TEAM)
    (tmp_path / "test_t.py").write_text(
        "import pytest\n\n@pytest.mark.req('TEAM-BEEP')\ndef test_a():\n    pass\n")
    refused = _pytest(tmp_path, "test_t.py")
    assert refused.returncode == 4 and "TEAM-BEEP" in refused.stderr
    assert "--rig-requirements" in refused.stderr
    by_option = _pytest(tmp_path, "test_t.py", "--rig-requirements", "team.toml")
    assert by_option.returncode == 0, by_option.stdout + by_option.stderr
    (tmp_path / "pytest.ini").write_text("[pytest]\nrig_requirements = team.toml\n")
    by_ini = _pytest(tmp_path, "test_t.py", "--rig-req", "TEAM-BEEP")
    assert by_ini.returncode == 0 and "1 passed" in by_ini.stdout, by_ini.stdout


def test_a_missing_or_broken_team_file_is_a_one_line_usage_error(tmp_path: Path) -> None:
    (tmp_path / "test_t.py").write_text("def test_a():\n    pass\n")
    missing = _pytest(tmp_path, "test_t.py", "--rig-requirements", "nope.toml")
    assert missing.returncode == 4
    assert "requirement catalogue: nope.toml: cannot read the requirements file" in missing.stderr
    (tmp_path / "dup.toml").write_text(TEAM + TEAM)
    dup = _pytest(tmp_path, "test_t.py", "--rig-requirements", "dup.toml")
    assert dup.returncode == 4 and "TEAM-BEEP is already defined in dup.toml" in dup.stderr
