"""Case files: what is accepted, and every kind of bad case rejected with a message naming the key."""

import copy
import math

import pytest

from sph.config import load_case, case_from_dict, stability_limits
from sph.errors import CaseError
from sph.kernels import get_kernel

GOOD = {
    "case": {"name": "t"},
    "fluid": {"rest_density": 1000.0, "particle_mass": 0.0008, "stiffness": 16.0, "viscosity": 1.0,
              "support_radius": 0.0161527},
    "body": [{"shape": "sphere", "center": [0.1, 0.1, 0.1], "radius": 0.05}],
    "domain": {"min": [0.0, 0.0, 0.0], "max": [0.2, 0.2, 0.2]},
    "time": {"dt": 0.0005, "end": 0.1},
    "output": {"interval": 0.01},
}


def changed(path, value):
    document = copy.deepcopy(GOOD)
    *parents, last = path
    target = document
    for key in parents:
        target = target[key]
    if value is KeyError:
        del target[last]
    else:
        target[last] = value
    return document


def test_good_case_loads_into_frozen_typed_config():
    case = case_from_dict(GOOD)
    assert case.fluid.kernel == "cubic_spline"
    assert case.fluid.gravity == (0.0, 0.0, -9.81)
    assert case.spacing == pytest.approx((0.0008 / 1000) ** (1 / 3))
    assert isinstance(case.domain.min, tuple)
    with pytest.raises(Exception):
        case.fluid.stiffness = 3.0  # frozen


@pytest.mark.parametrize("path, value, message", [
    (("fluid", "viscosty"), 1.0, "unknown key 'fluid.viscosty' (did you mean 'viscosity'?)"),
    (("tme",), {"dt": 0.001}, "unknown key 'tme' (did you mean 'time'?)"),
    (("fluid", "viscosity"), "high", "'fluid.viscosity' must be a number, got 'high'"),
    (("fluid", "viscosity"), -1.0, "'fluid.viscosity' must be a finite number >= 0"),
    (("fluid", "particle_mass"), 0.0, "'fluid.particle_mass' must be a finite number > 0"),
    (("fluid", "particle_mass"), -0.1, "'fluid.particle_mass' must be a finite number > 0"),
    (("fluid", "support_radius"), True, "'fluid.support_radius' must be a number, got True"),
    (("fluid", "kernel"), "quartic", "'fluid.kernel' must be one of 'cubic_spline', 'gaussian', 'muller', 'wendland'"),
    (("fluid", "gravity"), [0.0, -9.81], "'fluid.gravity' must be an array of 3 numbers"),
    (("fluid", "stiffness"), KeyError, "missing key 'fluid.stiffness'"),
    (("time", "dt"), 0.0, "'time.dt' must be a finite number > 0"),
    (("time", "dt"), -0.001, "'time.dt' must be a finite number > 0"),
    (("time", "end"), math.inf, "'time.end' must be a finite number > 0"),
    (("output", "interval"), 0.0001, "'output.interval' (0.0001 s) must be at least 'time.dt'"),
    (("output", "fields"), ["velocity", "vorticity"], "'output.fields' must be a subset of"),
    (("output", "checkpoint_every"), 0, "'output.checkpoint_every' must be an integer > 0"),
    (("domain", "restitution"), 1.5, "'domain.restitution' must be a number in [0, 1]"),
    (("domain", "max"), [0.2, 0.0, 0.2], "'domain.max[1]' must be greater than 'domain.min[1]'"),
    (("body",), [], "'body' must be an array of tables"),
    (("body",), KeyError, "missing fluid bodies"),
    (("body", 0, "shape"), "cone", "'body[0].shape' must be one of 'sphere', 'box'"),
    (("body",), [{"shape": "box", "min": [0.1, 0.1, 0.1], "max": [0.105, 0.15, 0.15]}],
     "'body[0]' holds no particle at spacing 0.009283 m"),
    (("body", 0, "center"), [0.1, 0.1, 0.19], "'body[0]' is not inside the domain box"),
    (("fluid", "spacing"), 0.01, "give exactly one of 'fluid.particle_mass' and 'fluid.spacing'"),
])
def test_bad_case_is_rejected_naming_the_key(path, value, message):
    with pytest.raises(CaseError) as error:
        case_from_dict(changed(path, value))
    assert message in str(error.value)


def test_empty_box_body_is_rejected():
    document = changed(("body",), [{"shape": "box", "min": [0.1, 0.1, 0.1], "max": [0.1, 0.15, 0.15]}])
    with pytest.raises(CaseError, match=r"'body\[0\]\.max' must be greater"):
        case_from_dict(document)


def test_time_step_above_courant_limit_is_refused_unless_overridden():
    """Courant: dt <= 0.25 (R/2) / sqrt(k); with k = 100 the limit is 1.0e-4 s, below dt = 5e-4 s."""
    document = changed(("fluid", "stiffness"), 100.0)
    with pytest.raises(CaseError) as error:
        case_from_dict(document)
    text = str(error.value)
    assert "exceeds the Courant stability limit 0.000202 s" in text
    assert "time.ignore_stability_limits" in text
    document["time"]["ignore_stability_limits"] = True
    assert case_from_dict(document).fluid.stiffness == 100.0


def test_stability_limits_formulas():
    case = case_from_dict(GOOD)
    limits = stability_limits(case, get_kernel("cubic_spline"))
    h = 0.0161527 / 2
    assert limits["Courant"] == pytest.approx(0.25 * h / 4.0)
    assert limits["viscous"] == pytest.approx(0.125 * h * h / 1e-3)
    assert limits["body-force"] == pytest.approx(0.25 * math.sqrt(h / 9.81))


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(CaseError, match="case file not found"):
        load_case(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[fluid\nrest_density = 1000\n")
    with pytest.raises(CaseError, match="malformed TOML"):
        load_case(bad)


def test_terrain_paths_resolve_relative_to_case_and_must_exist(tmp_path):
    import tomllib  # noqa: F401 (the document below is plain data)

    (tmp_path / "maps").mkdir()
    document = copy.deepcopy(GOOD)
    document["terrain"] = {"height_map": "maps/height.png", "extent": [0.2, 0.2], "height_range": [0.0, 0.05]}
    with pytest.raises(CaseError, match=r"'terrain.height_map': file not found: .*maps/height.png"):
        case_from_dict(document, base=tmp_path)


def test_case_format_doc_is_generated_from_the_schema():
    import subprocess
    import sys

    from conftest import REPO

    result = subprocess.run([sys.executable, str(REPO / "tools" / "case_docs.py"), "--check"],
                            capture_output=True, text=True, cwd=REPO)
    assert result.returncode == 0, result.stderr


def test_minimal_example_in_docs_loads(tmp_path):
    from conftest import REPO

    text = (REPO / "docs" / "case-format.md").read_text()
    example = text.split("```toml\n", 1)[1].split("```", 1)[0]
    (tmp_path / "c.toml").write_text(example)
    assert load_case(tmp_path / "c.toml").case.name == "sphere_in_box"


# --------------------------------------------------------------------------------------------------------
# Overrides: keys of a case file set from code (sph.load_case(path, overrides=...)).


def _write_good(tmp_path):
    import tomli_w

    path = tmp_path / "good.toml"
    path.write_text(tomli_w.dumps(GOOD))
    return path


def test_overrides_set_keys_and_the_case_text_records_them(tmp_path):
    import tomllib

    path = _write_good(tmp_path)
    case = load_case(path, overrides={"time.dt": 0.00025, "body[0].radius": 0.04, "case.description": "finer"})
    assert (case.time.dt, case.bodies[0].radius, case.case.description) == (0.00025, 0.04, "finer")
    assert case.fluid == load_case(path).fluid  # the rest as in the file
    # The text is the document as run: read back, it is the same case.
    assert case_from_dict(tomllib.loads(case.text), base=tmp_path) == case.__class__(**{
        **case.__dict__, "source": None})
    assert load_case(path).text == path.read_text()  # without overrides, the file's own text


@pytest.mark.parametrize("overrides, message", [
    ({"time.dtt": 0.001}, r"time\.dtt"),                      # unknown key, named with its path
    ({"fluid.viscosity": "thick"}, r"fluid\.viscosity"),      # wrong type
    ({"time.dt": -1.0}, r"time\.dt"),                         # out of range
    ({"body[3].radius": 0.01}, r"1 'body' entries, so no 'body\[3\]'"),
    ({"time.dt.x": 1.0}, r"'time\.dt' is a value, not a table"),
    ({"time..dt": 1.0}, r"is not a key"),
])
def test_bad_overrides_get_one_message_naming_the_key(tmp_path, overrides, message):
    with pytest.raises(CaseError, match=message):
        load_case(_write_good(tmp_path), overrides=overrides)
