"""Pressure probes and water-height gauges (sph/probes.py): what they read on fields known in closed form, the
one message a bad probe gets, probes.csv through a stop and a resume, and its plot."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from backends.numpy_ref import NumpyBackend
from sph.cli import main as cli_main
from sph.config import KERNELS, case_from_dict, load_case
from sph.errors import CaseError
from sph.io.run_folder import RunFolder, RunFolderError
from sph.kernels import get_kernel
from sph.model import ParticleState
from sph.probes import ProbeRecorder, ProbeSet, read_probes
from sph.run import Pacer, load_resume, run_case
from sph.seeding import seed_particles
from tests.test_reliability import ReorderingBackend, StopAtStep, emulated_gpu_backend

RHO0, G, DP = 1000.0, 9.81, 0.01


def document(**changes) -> dict:
    """A tank 0.2 x 0.2 x 0.2 m holding a block of water 0.2 x 0.2 x 0.12 m at spacing 0.01 m, R = 2 dp."""
    doc = {
        "case": {"name": "probes"},
        "fluid": {"rest_density": RHO0, "spacing": DP, "stiffness": 100.0, "viscosity": 1.0,
                  "support_radius": 2 * DP, "gravity": [0.0, 0.0, -G]},
        "body": [{"shape": "box", "min": [0.0, 0.0, 0.0], "max": [0.2, 0.2, 0.12]}],
        "domain": {"min": [0.0, 0.0, 0.0], "max": [0.2, 0.2, 0.2]},
        "time": {"dt": 1e-4, "end": 0.01},
        "output": {"interval": 0.0025},
        "probe": [{"name": "P1", "position": [0.1031, 0.0987, 0.0623]}],
        "gauge": [{"name": "H1", "position": [0.1, 0.1]}],
    }
    for key, value in changes.items():
        if value is None:
            doc.pop(key, None)
        elif isinstance(value, dict) and key not in ("probe", "gauge", "body"):
            doc[key] = {**doc.get(key, {}), **value}
        else:
            doc[key] = value
    return doc


def hydrostatic_state(case, surface: float) -> ParticleState:
    """The case's lattice at rest with P = rho0 g (surface - z) set by hand (and rho from the linear EOS)."""
    state = seed_particles(case)
    depth = surface - state.position[:, 2]
    state.pressure[:] = RHO0 * G * depth
    state.density[:] = RHO0 + RHO0 * G * depth / case.fluid.stiffness
    return state


def brute_force_pressure(case, state, point) -> float:
    """sum_j P_j W_j V_j / sum_j W_j V_j, one particle at a time."""
    kernel, R, m = get_kernel(case.fluid.kernel), case.fluid.support_radius, case.particle_mass
    top = bottom = 0.0
    for x, p, rho in zip(state.position, state.pressure, state.density):
        w = float(kernel.w(np.array([np.linalg.norm(np.asarray(point) - x)]), R)[0]) * m / rho
        top, bottom = top + w * p, bottom + w
    return top / bottom if bottom > 0 else math.nan


# ----------------------------------------------------------------------------------------------------------
# What they read.


@pytest.mark.parametrize("kernel", KERNELS)
def test_pressure_probe_reads_rho0_g_d_in_a_tank_at_rest(kernel):
    case = case_from_dict(document(fluid={"kernel": kernel}))
    state = hydrostatic_state(case, surface=0.12)
    probes = ProbeSet(case)
    point = case.pressure_probes[0].position
    exact = RHO0 * G * (0.12 - point[2])
    (reading,) = probes.read(state)[:1]
    assert reading == pytest.approx(exact, rel=0.01)
    # The vectorised sums equal the particle-by-particle ones, however they are chunked.
    assert reading == pytest.approx(brute_force_pressure(case, state, point), rel=1e-12)
    assert probes.read(state, max_pairs=7)[0] == pytest.approx(reading, rel=1e-12)


def test_probe_reading_does_not_depend_on_row_order():
    case = case_from_dict(document())
    state = hydrostatic_state(case, surface=0.12)
    order = np.random.default_rng(3).permutation(state.count)
    shuffled = state.map_arrays(lambda a: a[order])
    assert ProbeSet(case).read(shuffled) == ProbeSet(case).read(state)  # same digits: summed in id order


def test_gauge_reads_the_height_of_a_resting_block_within_a_spacing():
    case = case_from_dict(document(gauge=[{"name": "H1", "position": [0.1, 0.1]},
                                          {"name": "H2", "position": [0.013, 0.171]},
                                          {"name": "H3", "position": [0.1, 0.1], "range": [0.05, 0.2]}]))
    state = seed_particles(case)  # at rest, rho = rho0
    heights = ProbeSet(case).read(state)[1:]
    for height in heights:
        assert abs(height - 0.12) < 0.25 * DP, heights  # measured: within 0.05 dp


def test_gauge_follows_gravity_along_another_axis():
    """Gravity along -y: the gauge's position is (x, z) and it reads the surface's y."""
    case = case_from_dict(document(fluid={"gravity": [0.0, -G, 0.0]},
                                   body=[{"shape": "box", "min": [0.0, 0.0, 0.0], "max": [0.2, 0.07, 0.2]}],
                                   gauge=[{"name": "H1", "position": [0.1, 0.05]}]))
    state = seed_particles(case)
    assert abs(ProbeSet(case).read(state)[1] - 0.07) < DP


def test_no_fluid_within_the_support_reads_nan():
    case = case_from_dict(document(
        body=[{"shape": "box", "min": [0.0, 0.0, 0.0], "max": [0.1, 0.2, 0.12]}],  # the half x < 0.1 is wet
        probe=[{"name": "air", "position": [0.1, 0.1, 0.15]},       # 3 cm above the water, R = 2 cm
               {"name": "dry", "position": [0.15, 0.1, 0.05]},      # beside the block
               {"name": "surface", "position": [0.05, 0.1, 0.125]}],  # within R of the surface: a reading
        gauge=[{"name": "Hdry", "position": [0.15, 0.1]},
               {"name": "Hhigh", "position": [0.05, 0.1], "range": [0.15, 0.2]}]))
    state = hydrostatic_state(case, surface=0.12)
    air, dry, surface, h_dry, h_high = ProbeSet(case).read(state)
    assert math.isnan(air) and math.isnan(dry) and math.isnan(h_dry) and math.isnan(h_high)
    assert math.isfinite(surface) and 0 <= surface < RHO0 * G * 0.02


# ----------------------------------------------------------------------------------------------------------
# Bad probes: one message naming the probe and the key.


@pytest.mark.parametrize("changes, words", [
    ({"probe": [{"name": "P1", "position": [0.1, 0.1, 0.3]}]}, ["'P1'", "probe[0].position", "outside the domain"]),
    ({"probe": [{"name": "P1", "positon": [0.1, 0.1, 0.1]}]}, ["'P1'", "probe[0].positon", "did you mean 'position'"]),
    ({"probe": [{"name": "P1", "position": [0.1, 0.1]}]}, ["'P1'", "probe[0].position", "3 numbers"]),
    ({"probe": [{"name": "A", "position": [0.1, 0.1, 0.1]}, {"name": "A", "position": [0.1, 0.1, 0.05]}]},
     ["'A'", "probe[1].name", "repeats"]),
    ({"gauge": [{"name": "P1", "position": [0.1, 0.1]}]}, ["'P1'", "gauge[0].name", "probe[0]"]),
    ({"gauge": [{"name": "H1", "position": [0.1, 0.25]}]}, ["'H1'", "gauge[0].position[1]", "outside"]),
    ({"gauge": [{"name": "H1", "position": [0.1, 0.1], "range": [0.1, 0.3]}]}, ["'H1'", "gauge[0].range", "leaves"]),
    ({"gauge": [{"name": "H1", "position": [0.1, 0.1], "range": [0.1, 0.05]}]}, ["'H1'", "gauge[0].range", "low < high"]),
    ({"fluid": {"gravity": [1.0, 0.0, -G]}}, ["'H1'", "fluid.gravity", "one axis"]),
    ({"probe": [{"name": "P,1", "position": [0.1, 0.1, 0.1]}]}, ["probe[0].name", "CSV"]),
    ({"probes": {"every": 0}}, ["probes.every", "> 0"]),
    ({"probes": {"evry": 3}}, ["probes.evry", "did you mean 'every'"]),
    ({"probe": {"name": "P1", "position": [0.1, 0.1, 0.1]}}, ["'probe'", "[[probe]]"]),
])
def test_a_bad_probe_gets_one_message(tmp_path, capsys, changes, words):
    with pytest.raises(CaseError) as caught:
        case_from_dict(document(**changes))
    for word in words:
        assert word in str(caught.value), str(caught.value)
    # Through the command line: that message and an exit code, no traceback.
    path = tmp_path / "bad.toml"
    path.write_text(tomli_w.dumps(document(**changes)))
    assert cli_main(["run", str(path), "--out", str(tmp_path / "out"), "--backend", "numpy"]) != 0
    err = capsys.readouterr().err
    assert words[0] in err and "Traceback" not in err


def test_probes_are_optional_and_round_trip_through_the_case_text():
    case = case_from_dict(document(probe=None, gauge=None))
    assert case.pressure_probes == () and case.height_gauges == () and case.probes.every is None
    with_probes = case_from_dict(document(probes={"every": 4}))
    import tomllib

    assert case_from_dict(tomllib.loads(with_probes.text)) == with_probes


# ----------------------------------------------------------------------------------------------------------
# probes.csv in a run folder.


TINY_PROBES = {
    "fluid": {"rest_density": RHO0, "spacing": DP, "stiffness": 16.0, "viscosity": 1.0, "support_radius": 0.02,
              "negative_pressure": "keep"},  # the tension of a small block: readings that are not 0
    "body": [{"shape": "box", "min": [0.0, 0.0, 0.0], "max": [0.05, 0.05, 0.05], "velocity": [0.3, 0.0, 0.0]}],
    "domain": {"min": [0.0, 0.0, 0.0], "max": [0.1, 0.1, 0.1]},
    "time": {"dt": 0.0005, "end": 0.02},                     # 40 steps
    "output": {"interval": 0.0025, "checkpoint_every": 3},   # a frame every 5 steps
    "probe": [{"name": "P1", "position": [0.03, 0.025, 0.01]}, {"name": "Pair", "position": [0.05, 0.05, 0.09]}],
    "gauge": [{"name": "H1", "position": [0.03, 0.025]}],
}


def tiny_case(tmp_path: Path, every: int | None) -> Path:
    doc = dict(TINY_PROBES, case={"name": "tiny-probes"})
    if every is not None:
        doc["probes"] = {"every": every}
    path = tmp_path / "tiny.toml"
    path.write_text(tomli_w.dumps(doc))
    return path


@pytest.mark.parametrize("backend_class, every, stop_step", [
    (NumpyBackend, None, 17),        # rows at the frames; the stop is between frames
    (ReorderingBackend, 3, 17),      # rows every 3 steps, out of step with the frames, rows reordered
    (ReorderingBackend, 3, 30),      # the stop on a frame, a checkpoint and a row
    (emulated_gpu_backend, 3, 17),   # the GPU backend's kernels and its own reordering, float32 states
])
def test_probes_csv_survives_a_stop_and_resume_bit_for_bit(tmp_path, monkeypatch, backend_class, every, stop_step):
    monkeypatch.setattr(Pacer, "SECONDS", 0.0)
    dtype = "float32" if backend_class is emulated_gpu_backend else "float64"
    case = load_case(tiny_case(tmp_path, every))
    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    run_case(case, backend_class(dtype), straight, progress=False)
    text = (straight / "probes.csv").read_text()
    table = read_probes(straight / "probes.csv")
    expected_steps = list(range(0, 41, 5)) if every is None else list(range(0, 40, every))
    assert table.step.tolist() == expected_steps
    assert text.splitlines()[0] == "time [s],step,P1 [Pa],Pair [Pa],H1 [m]"
    assert np.allclose(table.time, table.step * 0.0005, rtol=0, atol=1e-15)
    assert np.all(np.isfinite(table.values("P1")) & (table.values("P1") != 0)) and np.all(np.isnan(table.values("Pair")))
    assert np.all((table.values("H1") > 0.03) & (table.values("H1") < 0.07))

    backend = StopAtStep(backend_class(dtype), stop_step, None)
    with pytest.raises(Exception):
        run_case(case, backend, stopped, progress=False, stop=backend.stop)
    rows = read_probes(stopped / "probes.csv").step
    assert rows.max() <= stop_step and rows.tolist() == [s for s in expected_steps if s <= stop_step]
    # A run killed after its last checkpoint leaves rows past it, the last one perhaps cut: the reader skips
    # the cut row, the resume drops both.
    with open(stopped / "probes.csv", "a") as stream:
        stream.write("0.0195,39,12.5,,0.04\n0.0195,39,12.5")
    assert read_probes(stopped / "probes.csv").step.tolist() == rows.tolist() + [39]
    resumed_case, checkpoint = load_resume(stopped)
    run_case(resumed_case, backend_class(dtype), stopped, progress=False, resume=checkpoint)
    assert (stopped / "probes.csv").read_bytes() == (straight / "probes.csv").read_bytes()


def test_a_case_without_probes_leaves_no_probes_csv(tmp_path):
    folder = tmp_path / "run"
    run_case(load_case(tiny_case(tmp_path, None)), NumpyBackend("float64"), folder, steps=5, progress=False)
    assert (folder / "probes.csv").is_file()
    doc = {k: v for k, v in TINY_PROBES.items() if k not in ("probe", "gauge")}
    path = tmp_path / "plain.toml"
    path.write_text(tomli_w.dumps(dict(doc, case={"name": "plain"})))
    run_case(load_case(path), NumpyBackend("float64"), folder, steps=5, progress=False)
    assert not (folder / "probes.csv").exists()  # the earlier run's file went with it
    with pytest.raises(RunFolderError, match="no probes.csv"):
        RunFolder(folder).probes()


def test_recorder_waits_for_sums_it_is_given_until_a_flush(tmp_path, monkeypatch):
    """With a backend's point sums (a callable of the instruments' points) a reading's row is made at the next
    flush, or once PENDING_READINGS readings wait, from the sums brought to the host together: the same rows,
    in reading order, as readings summed at once; a reading summed at once after them keeps the order."""
    import sph.probes as probes_module
    from sph.probes import group_sums

    case = load_case(tiny_case(tmp_path, None))
    host = seed_particles(case)
    states = []
    for k in range(5):
        moved = host.replace(position=host.position + 0.001 * k, pressure=host.pressure + 10.0 * k)
        moved.step, moved.time = k, 0.0005 * k
        states.append(moved)
    at_once, later = ProbeRecorder(case, tmp_path / "a"), ProbeRecorder(case, tmp_path / "b")
    calls = []

    def point_sums(groups):
        calls.append(len(groups))
        return group_sums(groups, states[len(calls) - 1], at_once.set.kernel, at_once.set.support_radius,
                          at_once.set.mass)

    monkeypatch.setattr(probes_module, "PENDING_READINGS", 3)
    for state in states[:4]:
        at_once.record(state)
        later.record(state, point_sums)
    assert len(later._rows) == 3 and len(later._pending) == 1  # three settled together, one waits
    at_once.record(states[4])
    later.record(states[4])  # summed at once: the waiting one is settled first
    written = {}
    for recorder, name in ((at_once, "a"), (later, "b")):
        recorder.flush(lambda what, work, name=name: written.setdefault(name, work))
    assert at_once._rows == later._rows == [] and calls == [3, 3, 3, 3]
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    written["a"](), written["b"]()
    rows = (tmp_path / "b" / "probes.csv").read_text()
    assert rows == (tmp_path / "a" / "probes.csv").read_text() and len(rows.splitlines()) == 5
    assert [line.split(",")[1] for line in rows.splitlines()] == ["0", "1", "2", "3", "4"]


def test_a_device_fault_keeps_the_last_good_checkpoint_while_readings_wait(tmp_path, monkeypatch):
    """A device that faults for good at step 22 (readings every 3 steps wait on it, a frame every 5 steps):
    the run raises the fault itself, and the last good frame's checkpoint (step 20) is written although the
    waiting readings can no longer be brought to the host; its rows end before it."""
    import sph.probes as probes_module
    from sph.io.checkpoint import checkpoint_path, read_checkpoint

    class DeviceFault(RuntimeError):
        pass

    class Faulty:
        def __init__(self, backend):
            self._backend, self.taken, self.broken = backend, 0, False

        def __getattr__(self, name):
            return getattr(self._backend, name)

        def repeat(self, stages, steps):
            for _ in range(steps):
                if self.taken == 22:
                    self.broken = True
                    raise DeviceFault("illegal memory access")
                stages()
                self.taken += 1

    monkeypatch.setattr(Pacer, "SECONDS", 0.0)
    backend = Faulty(emulated_gpu_backend("float32"))
    to_host = probes_module._to_host

    def failing_to_host(array):
        if backend.broken:
            raise DeviceFault("every later call fails")
        return to_host(array)

    monkeypatch.setattr(probes_module, "_to_host", failing_to_host)
    with pytest.raises(DeviceFault, match="illegal memory access"):
        run_case(load_case(tiny_case(tmp_path, 3)), backend, tmp_path / "run", progress=False)
    assert read_checkpoint(checkpoint_path(tmp_path / "run")).step == 20
    assert read_probes(tmp_path / "run" / "probes.csv").step.max() <= 20


def test_recorder_rewrites_a_stale_header_on_a_fresh_run(tmp_path):
    case = load_case(tiny_case(tmp_path, None))
    (tmp_path / "probes.csv").write_text("time [s],step,old [Pa]\n0.0,0,1.0\n")
    recorder = ProbeRecorder(case, tmp_path)
    recorder.start(None)
    assert (tmp_path / "probes.csv").read_text() == "time [s],step,P1 [Pa],Pair [Pa],H1 [m]\n"


def test_validate_probes_writes_the_plot(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    folder = tmp_path / "run"
    run_case(load_case(tiny_case(tmp_path, 2)), NumpyBackend("float64"), folder, steps=10, progress=False)
    out = tmp_path / "plots" / "p.png"
    assert cli_main(["validate", "probes", str(folder), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    printed = capsys.readouterr().out
    assert "6 readings" in printed and "Pair: no fluid there" in printed and "H1:" in printed
    assert cli_main(["validate", "probes", str(folder)]) == 0
    assert (folder / "validation" / "probes.png").is_file()
    measured = tmp_path / "measured.csv"
    measured.write_text("t [s],H1 [m],P9\n0.0,0.05,1.0\n0.004,0.049,\n")
    out.unlink()
    assert cli_main(["validate", "probes", str(folder), "--out", str(out), "--reference", "lab", str(measured)]) == 0
    assert out.is_file()


def test_validate_probes_refuses_a_reference_that_matches_no_probe(tmp_path, capsys):
    folder = tmp_path / "run"
    run_case(load_case(tiny_case(tmp_path, None)), NumpyBackend("float64"), folder, steps=5, progress=False)
    measured = tmp_path / "measured.csv"
    measured.write_text("t,Q1,Q2\n0.0,1.0,2.0\n")
    assert cli_main(["validate", "probes", str(folder), "--reference", "lab", str(measured)]) != 0
    err = capsys.readouterr().err
    assert "no column named like a probe" in err and "P1, Pair, H1" in err and "Q1, Q2" in err
    measured.write_text("t,P1\n0.0,x\n")
    assert cli_main(["validate", "probes", str(folder), "--reference", "lab", str(measured)]) != 0
    assert "cannot read the reference" in capsys.readouterr().err


def test_validate_probes_without_matplotlib_says_how_to_get_it(tmp_path, monkeypatch, capsys):
    folder = tmp_path / "run"
    run_case(load_case(tiny_case(tmp_path, None)), NumpyBackend("float64"), folder, steps=5, progress=False)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib raises ImportError
    assert cli_main(["validate", "probes", str(folder)]) != 0
    err = capsys.readouterr().err
    assert "matplotlib" in err and "render" in err and "Traceback" not in err
