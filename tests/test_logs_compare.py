"""``python -m pipeline.logs compare`` (``make compare``): two sweep trials in one Rerun
recording, read back with Rerun's reader and checked against the runs' own MCAP logs; and the
user errors, each one line and exit code 2."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

rr = pytest.importorskip("rerun")
from mcap.reader import make_reader  # noqa: E402
from mcap_protobuf.decoder import DecoderFactory  # noqa: E402
from rerun.chunk import RrdReader  # noqa: E402

from pipeline.logs.__main__ import main  # noqa: E402
from pipeline.logs.compare import APPLICATION_ID, BACKGROUNDS, MIN_CONTRAST, TRUTH_COLOR, contrast  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
STEPS = 40  # data.max_steps of the trials
GAMMAS = ("0.3", "0.6")
QUIET = ["tracking=off", "progress=false", "report.figures=false"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A grid sweep (one process): ``network.sheet.gamma`` on one simulated drive (jobs 0, 1)
    and on a CSV drive (jobs 2, 3: no drive in common with the others); both models, MCAP logs."""
    tmp = tmp_path_factory.mktemp("compare")
    t = np.arange(31) * 0.5
    pd.DataFrame({"t": t, "v": 4.0 + np.sin(t), "w": 0.05 * np.cos(0.3 * t)}).to_csv(tmp / "odom.csv", index=False)
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline", "--multirun", "data=city,csv", f"data.file={tmp / 'odom.csv'}",
         "data.n_drives=1", "data.length_km=0.6", f"data.max_steps={STEPS}", "data.plot_map=false", "logs=light",
         "logs.rerun=false", f"network.sheet.gamma={','.join(GAMMAS)}", f"hydra.sweep.dir={tmp / 'sweep'}", *QUIET],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=900)
    except subprocess.TimeoutExpired:
        proc.kill()  # this test's own process, by its handle
        raise
    assert proc.returncode == 0, (out[-2000:], err[-3000:])
    sweep = tmp / "sweep"
    return {"a": sweep / "0", "b": sweep / "1", "sweep": sweep, "csv": sweep / "2"}


def _mcap_steps(path: Path) -> dict[str, np.ndarray]:
    """Every per-step record of a run's ``run.mcap`` (``/steps``), read with the mcap reader."""
    cols: dict[str, list[float]] = {k: [] for k in ("step", "est_x", "est_y", "true_x", "true_y", "error_m")}
    with path.open("rb") as f:
        for _, _, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=["/steps"], log_time_order=True):
            for k, v in cols.items():
                v.extend(getattr(msg, k))
    return {k: np.asarray(v) for k, v in cols.items()}


def _rgb(packed: int) -> tuple[int, int, int]:
    return (packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255


def _column(store: Any, entity: str, component: str, index: str | None = "step") -> list[Any]:
    t = store.reader(index=index, contents=entity).to_arrow_table()
    return list(t.column(f"{entity}:{component}").to_pylist())


def _static(reader: RrdReader, entity: str, component: str) -> Any:
    for chunk in reader.stream():
        if str(chunk.entity_path) == entity:
            batch = chunk.to_record_batch()
            if component in batch.schema.names:
                return batch.column(component).to_pylist()[-1]
    raise AssertionError(f"{entity} has no {component}")


def test_make_compare_puts_two_sweep_trials_in_one_recording(runs: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "cmp.rrd"
    env = {**os.environ, "PYTHON": sys.executable}
    done = subprocess.run(["make", "-s", "compare", f"A={runs['a']}", f"B={runs['b']}", f"OUT={out}"], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=600, check=False)
    assert done.returncode == 0, (done.stdout[-2000:], done.stderr[-3000:])
    assert f"drive helsinki/0, {STEPS} steps, 4 estimates" in done.stdout

    reader = RrdReader(str(out))
    (recording,) = reader.recordings()
    assert recording.application_id == APPLICATION_ID
    assert [b.application_id for b in reader.blueprints()] == [APPLICATION_ID]  # its layout comes with it
    store = reader.stream().collect()
    entities = {str(c.entity_path) for c in reader.stream()}

    truth = np.array(_column(store, "/world/view/truth/position", "Points2D:positions"))[:, 0]
    assert truth.shape == (STEPS + 1, 2)
    estimates, colors = {}, []
    for run, gamma in zip((runs["a"], runs["b"]), GAMMAS, strict=True):
        label = f"sweep/{run.name} (network.sheet.gamma={gamma})"  # only the override that differs
        for model in ("multi", "single"):
            logged = _mcap_steps(run / "logs" / model / "helsinki__0" / "run.mcap")
            assert logged["step"].tolist() == list(range(STEPS + 1))  # the run's own log is whole
            part = f"{rr.escape_entity_path_part(label)}/{model}"
            pos = f"/world/view/estimate/{part}/position"
            assert pos in entities and f"/error/{part}" in entities
            steps = store.reader(index="step", contents=pos).to_arrow_table().column("step").to_pylist()
            assert steps == list(range(STEPS + 1))  # every pose of the drive
            est = np.array(_column(store, pos, "Points2D:positions"))[:, 0]
            # the values are the run's: estimate and truth as its MCAP holds them (same local frame)
            np.testing.assert_allclose(est, np.column_stack((logged["est_x"], logged["est_y"])), atol=1e-3)
            np.testing.assert_allclose(truth, np.column_stack((logged["true_x"], logged["true_y"])), atol=1e-3)
            error = np.array(_column(store, f"/error/{part}", "Scalars:scalars"))[:, 0]
            np.testing.assert_allclose(error, np.hypot(*(est - truth).T), atol=2e-3)
            np.testing.assert_allclose(error, logged["error_m"], atol=1e-6)
            assert _static(reader, f"/error/{part}", "SeriesLines:names") == [f"{label}/{model}"]
            assert _static(reader, pos, "Points2D:labels") == [f"{label}/{model}"]
            assert error[-1] > 0
            estimates[(gamma, model)] = est
            colors.append(_rgb(_static(reader, f"/error/{part}", "SeriesLines:colors")[0]))
            assert _rgb(_static(reader, pos, "Points2D:colors")[0]) == colors[-1]  # one colour per estimate
    # the two parameter sets are really two: their multiscale estimates part
    assert np.abs(estimates[("0.3", "multi")] - estimates[("0.6", "multi")]).max() > 1e-3
    # distinct colours, each readable on the light and the dark theme (WCAG contrast measured)
    truth_color = _rgb(_static(reader, "/world/view/truth/path", "LineStrips2D:colors")[0])
    assert truth_color == TRUTH_COLOR and len({truth_color, *colors}) == 5
    for c in (truth_color, *colors):
        assert min(contrast(c, bg) for bg in BACKGROUNDS.values()) >= MIN_CONTRAST, c
    # north up: the 2-D content sits under the y-flip
    assert _static(reader, "/world/view", "Transform3D:scale") == [[1.0, -1.0, 1.0]]
    text = _column(store, "/runs", "TextDocument:text", index=None)[0][0]
    assert str(runs["a"].resolve()) in text and "network.sheet.gamma=0.6" in text

    views = {}
    for chunk in reader.stream(store=reader.blueprints()[0]):
        batch = chunk.to_record_batch()
        if "ViewBlueprint:class_identifier" in batch.schema.names:
            views[batch.column("ViewBlueprint:class_identifier").to_pylist()[0][0]] = (
                batch.column("ViewBlueprint:space_origin").to_pylist()[0][0], str(chunk.entity_path))
        if "PlotLegend:visible" in batch.schema.names:
            legend = (str(chunk.entity_path), batch.column("PlotLegend:visible").to_pylist()[0][0])
    assert views["2D"][0] == "/world" and views["TimeSeries"][0] == "/error"
    assert legend == (f"{views['TimeSeries'][1]}/PlotLegend", True)


def _fails(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    code = main(["compare", *argv])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("error: ") and err.count("\n") == 1, err  # one line, no traceback
    return err


def test_user_errors_are_one_line(runs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "x.rrd"
    a, b = str(runs["a"]), str(runs["b"])
    assert "two run folders or more, got 1" in _fails(capsys, a, "-o", str(out))
    empty = tmp_path / "empty"
    empty.mkdir()
    assert f"{empty} is not a run folder" in _fails(capsys, a, str(empty), "-o", str(out))
    err = _fails(capsys, str(runs["sweep"]), a, "-o", str(out))
    assert "is a sweep folder" in err and str(runs["sweep"] / "0") in err
    err = _fails(capsys, a, str(runs["csv"]), "-o", str(out))
    assert "share no drive" in err and "helsinki/0" in err and "csv/odom" in err
    err = _fails(capsys, a, b, "--drive", "csv/odom", "-o", str(out))
    assert f"--drive csv/odom: not in run {a}" in err and "helsinki/0" in err
    assert "given twice" in _fails(capsys, a, a, "-o", str(out))
    assert not out.exists() and not list(tmp_path.glob(".x.rrd*"))  # nothing written


def test_runs_of_different_lengths_are_compared_on_the_steps_they_share(
        runs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Trial ``a`` again with fewer steps (``data.max_steps``): the recording holds the steps both
    runs tracked, each estimate as its own run logged it, and a note says what was left out."""
    short_steps = 25
    short = tmp_path / "short"
    done = subprocess.run(
        [sys.executable, "-m", "pipeline", "data.n_drives=1", "data.length_km=0.6", f"data.max_steps={short_steps}",
         "data.plot_map=false", "logs=light", "logs.rerun=false", f"network.sheet.gamma={GAMMAS[0]}",
         f"hydra.run.dir={short}", *QUIET], cwd=ROOT, capture_output=True, text=True, timeout=600, check=False)
    assert done.returncode == 0, (done.stdout[-2000:], done.stderr[-3000:])
    out = tmp_path / "cmp.rrd"
    assert main(["compare", str(runs["a"]), str(short), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"the runs tracked {short_steps} or {STEPS} steps of drive helsinki/0" in printed, printed
    assert f"compared on the first {short_steps}" in printed

    store = RrdReader(str(out)).stream().collect()
    truth = np.array(_column(store, "/world/view/truth/position", "Points2D:positions"))[:, 0]
    assert truth.shape == (short_steps + 1, 2)
    shown = {}
    entities = {str(c.entity_path) for c in RrdReader(str(out)).stream()}
    for run, name in ((runs["a"], "sweep/0"), (short, "short")):  # labels: folder (differing overrides)
        logged = _mcap_steps(run / "logs" / "multi" / "helsinki__0" / "run.mcap")
        prefix = f"/world/view/estimate/{rr.escape_entity_path_part(name + ' (')}"
        (pos,) = [p for p in entities if p.startswith(prefix) and p.endswith("/multi/position")]
        est = np.array(_column(store, pos, "Points2D:positions"))[:, 0]
        assert est.shape == (short_steps + 1, 2)
        # each estimate is its run's own (its MCAP), cut to the shared steps
        np.testing.assert_allclose(est, np.column_stack((logged["est_x"], logged["est_y"]))[: short_steps + 1],
                                   atol=1e-3)
        assert np.hypot(*(est - truth).T)[-1] > 0  # a real estimate, not the truth
        shown[name] = est
    # the same parameters on the same drive: the shorter run is the longer one's beginning
    np.testing.assert_allclose(shown["short"], shown["sweep/0"], atol=1e-9)
