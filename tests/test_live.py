"""Live state to Rerun: `caveflow run --rerun-save` records what the viewer would show, and
`caveflow view` turns a finished run's outputs into a recording. Both are read back with
Rerun's own reader (rerun.chunk.RrdReader), as a user's script or the viewer would."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

rerun = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from caveflow.core.cli import main  # noqa: E402
from caveflow.core.live.rerun_log import grid_mesh  # noqa: E402
from caveflow.core.live.viewer import default_every, material_colours  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CASE = REPO / "schedules" / "teniente_30x15"


def read_rrd(path: Path) -> tuple[dict[str, set[int]], dict[str, set[str]], set[str], dict[str, int]]:
    """Per entity: the shifts it was logged at, its components, the time lines seen, and its
    rows logged over time."""
    shifts: dict[str, set[int]] = defaultdict(set)
    components: dict[str, set[str]] = defaultdict(set)
    rows: dict[str, int] = defaultdict(int)
    timelines: set[str] = set()
    for chunk in RrdReader(path).store().stream():
        batch = chunk.to_record_batch()
        components[chunk.entity_path].update(n for n in batch.schema.names if ":" in n)
        if chunk.is_static:
            continue
        timelines.update(chunk.timeline_names)
        rows[chunk.entity_path] += chunk.num_rows
        if "shift" in batch.schema.names:
            shifts[chunk.entity_path].update(int(v) for v in batch.column("shift").to_pylist())
    return shifts, components, timelines, rows


def test_a_recorded_run_has_the_cave_the_series_and_the_events_on_both_time_lines(tmp_path):
    out, rrd = tmp_path / "run", tmp_path / "run.rrd"
    assert main(["run", str(CASE), "--out", str(out), "--quiet", "--shifts", "23",
                 "--rerun-save", str(rrd), "--rerun-every", "5"]) == 0
    shifts, components, timelines, _ = read_rrd(rrd)
    assert {"shift", "date"} <= timelines  # the schedule has dates
    for entity in ("/cave/drawpoints", "/cave/moved", "/cave/surface", "/series/grade",
                   "/series/dilution_pct", "/series/pct_column"):
        assert entity in shifts, entity
    # frames: the state before the first draw, every 5th shift, and the last
    drawn = sorted(pd.read_parquet(out / "draw.parquet")["shift"].unique())
    first, last = int(drawn[0]), int(drawn[-1])
    expected = {first} | {int(s) for n, s in enumerate(drawn, 1) if n % 5 == 0} | {last}
    assert shifts["/cave/moved"] == expected
    assert shifts["/series/grade"] == expected and shifts["/cave/surface"] == expected
    assert "Points3D:class_ids" in components["/cave/drawpoints"]  # status colours
    assert {"Points3D:labels", "Points3D:positions"} <= components["/cave/drawpoints"]
    assert {"Points3D:positions", "Points3D:colors"} <= components["/cave/moved"]
    assert "Mesh3D:triangle_indices" in components["/cave/surface"]
    assert "Mesh3D:vertex_positions" in components["/cave/surface"]
    assert len(RrdReader(rrd).blueprints()) == 1  # opens on the caveflow layout
    # the series hold each drawpoint's value at its last shift drawn up to the frame
    draw = pd.read_parquet(out / "draw.parquet")
    drawn_rows = draw[draw["tonnes"] > 0].sort_values("shift")
    ids = list(pd.read_parquet(out / "drawpoints.parquet")["id"])
    checked = 0
    for chunk in RrdReader(rrd).store().stream():
        metric = chunk.entity_path.removeprefix("/series/")
        if metric not in ("grade", "pct_column") or chunk.is_static:
            continue
        batch = chunk.to_record_batch().to_pandas()
        for frame, values in zip(batch["shift"], batch["Scalars:scalars"], strict=True):
            if frame == first:  # the state before the first draw: nothing drawn yet
                assert np.isnan(np.asarray(values, float)).all()
                continue
            upto = drawn_rows[drawn_rows["shift"] <= frame].groupby("drawpoint")[metric].last()
            want = upto.reindex(ids)
            want = (want.fillna(0.0) if metric == "pct_column" else want).to_numpy(float)  # 0 % until drawn
            assert np.allclose(np.asarray(values, float), want, equal_nan=True), (metric, frame)
            checked += 1
    assert checked == 2 * (len(expected) - 1)


def test_the_voxel_cloud_is_bounded_and_every_event_is_logged_at_its_shift(tmp_path):
    out, rrd = tmp_path / "run", tmp_path / "run.rrd"
    assert main(["run", str(CASE), "--out", str(out), "--quiet", "--shifts", "1000",
                 "--rerun-save", str(rrd), "--rerun-every", "250", "--rerun-points", "500"]) == 0
    # every event of the run (dilution entries from shift ~800 on), at its own shift, not
    # only at the frames
    events = pd.read_parquet(out / "events.parquet")
    shifts, _, _, rows = read_rrd(rrd)
    assert len(events) > 0
    assert shifts["/events"] == set(events["shift"].astype(int)) and rows["/events"] == len(events)
    counts, colours = [], set()
    for chunk in RrdReader(rrd).store().stream():
        if chunk.entity_path != "/cave/moved" or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        for row in batch.column("Points3D:positions").to_pylist():
            counts.append(len(row or []))
        for row in batch.column("Points3D:colors").to_pylist():
            colours.update(row or [])
    assert max(counts) <= 500 and max(counts) > 100  # subsampled to the bound, not emptied
    assert counts[0] == 0  # nothing has moved before the first draw
    assert len(colours) >= 2  # ore and waste (dilution) both move by shift 1000


def test_view_turns_a_finished_run_into_a_recording(tmp_path):
    out, rrd = tmp_path / "run", tmp_path / "view.rrd"
    assert main(["run", str(CASE), "--out", str(out), "--quiet", "--shifts", "60"]) == 0
    assert main(["view", str(out), "--save", str(rrd)]) == 0
    shifts, components, timelines, rows = read_rrd(rrd)
    draw = pd.read_parquet(out / "draw.parquet")
    n_shifts = draw["shift"].nunique()
    assert {"shift", "date"} <= timelines
    assert rows["/series/grade"] == n_shifts and rows["/cave/drawpoints"] == n_shifts
    assert shifts["/series/dilution_pct"] == set(draw["shift"].astype(int))
    assert "Boxes3D:half_sizes" in components["/cave/grid"]  # the grid's extent, from run.json
    events = pd.read_parquet(out / "events.parquet")
    assert rows.get("/events", 0) == len(events)
    # old runs without drawpoints.parquet still view, from the case run.json names; without
    # the Parquet tables, from events.mcap
    (out / "drawpoints.parquet").unlink()
    assert main(["view", str(out), "--save", str(tmp_path / "again.rrd")]) == 0
    (out / "draw.parquet").unlink()
    (out / "events.parquet").unlink()
    assert main(["view", str(out), "--save", str(tmp_path / "mcap.rrd")]) == 0
    _, _, _, from_mcap = read_rrd(tmp_path / "mcap.rrd")
    assert from_mcap["/series/grade"] == n_shifts and from_mcap.get("/events", 0) == len(events)


def test_view_shows_the_saved_states_of_a_run(tmp_path):
    out, rrd = tmp_path / "run", tmp_path / "view.rrd"
    assert main(["run", str(CASE), "--out", str(out), "--quiet", "--shifts", "60", "--save-state", "20,59"]) == 0
    assert main(["view", str(out), "--save", str(rrd)]) == 0
    shifts, components, _, rows = read_rrd(rrd)
    assert rows["/cave/state"] == 2 and {20, 59} <= shifts["/cave/state"]
    assert "Points3D:positions" in components["/cave/state"]


def test_bad_live_options_are_errors_and_keep_earlier_outputs(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", str(CASE), "--out", str(out), "--quiet", "--shifts", "3"]) == 0
    before = (out / "draw.parquet").read_bytes()
    assert main(["run", str(CASE), "--out", str(out), "--quiet", "--rerun-save", str(tmp_path / "x.rrd"),
                 "--rerun-every", "0"]) == 2
    assert "--rerun-every" in capsys.readouterr().err
    # the logging process starts before the case is read; stopped on bad input, it writes nothing
    assert not (tmp_path / "x.rrd").exists()
    assert main(["run", str(tmp_path / "no_case"), "--out", str(out), "--quiet", "--rerun-save",
                 str(tmp_path / "y.rrd")]) == 2
    assert "no case here" in capsys.readouterr().err
    assert not (tmp_path / "y.rrd").exists()
    blocked = tmp_path / "a_file"
    blocked.write_text("")
    assert main(["run", str(CASE), "--out", str(out), "--quiet", "--rerun-save", str(blocked / "x.rrd")]) == 2
    assert "--rerun-save: cannot write here" in capsys.readouterr().err
    assert main(["view", str(tmp_path / "nowhere"), "--save", str(tmp_path / "v.rrd")]) == 2
    assert "no such run folder" in capsys.readouterr().err
    assert (out / "draw.parquet").read_bytes() == before


def test_spawning_a_viewer_without_a_display_says_what_to_do_instead(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    assert main(["run", str(CASE), "--out", str(tmp_path / "run"), "--quiet", "--shifts", "3", "--rerun"]) == 2
    err = capsys.readouterr().err
    assert "no display" in err and "--rerun-save" in err
    assert not (tmp_path / "run").exists()


def test_helpers():
    assert default_every(2819) == 8 and default_every(10) == 1
    tris = grid_mesh(3, 4)
    assert tris.shape == (2 * 2 * 3, 3) and tris.max() == 11
    c = material_colours(["ore", "waste", "limonite"], ["waste", "limonite"])
    assert len({tuple(v) for v in c}) == 3 and c[1][0] > c[1][2]  # dilution warm
    assert np.issubdtype(c.dtype, np.uint8)


def test_the_spawned_viewer_listens_on_loopback_only(monkeypatch):
    """`--rerun` starts the viewer with `--bind 127.0.0.1` (Rerun's own default is every
    interface) and streams to it there; a viewer already listening on the port is reused."""
    import socket

    from caveflow.core.live import rerun_log

    started = []
    listening = iter([False, False, True])
    monkeypatch.setattr(rerun_log, "_listening", lambda port: next(listening))
    monkeypatch.setattr(rerun_log.subprocess, "Popen", lambda args, **kw: started.append(args))
    assert rerun_log.spawn_viewer(9999) == "rerun+http://127.0.0.1:9999/proxy"
    args = started[0]
    assert args[args.index("--bind") + 1] == "127.0.0.1" and args[args.index("--port") + 1] == "9999"
    monkeypatch.undo()

    with socket.socket() as server:  # something already listening on loopback: no second viewer
        server.bind(("127.0.0.1", 0))
        server.listen()
        port = server.getsockname()[1]
        monkeypatch.setattr(rerun_log.subprocess, "Popen", lambda *a, **k: pytest.fail("spawned a viewer"))
        assert rerun_log.spawn_viewer(port) == f"rerun+http://127.0.0.1:{port}/proxy"
