"""Writing caveflow's frames to a Rerun recording (rerun-sdk 0.41), in this process or in a
child process.

`FrameWriter` logs what `live.RerunSink` takes from a run (a start, frames, event batches:
numpy arrays and lists, see its methods) to an open recording stream. `ProcessWriter` sends
the same calls to `python -m caveflow.core.live.rerun_log`, a child process that imports the SDK,
opens the recording and logs them there. Importing rerun and its set-up on the first log
call cost a second or more of CPU once per process; the child is started before the case is read, so
that runs beside reading the case instead of beside the walk (`benchmarks/run.py --only
rerun`). This module imports only numpy and the standard library, so the child starts
without pandas or numba; rerun is imported when a stream is opened or warmed up.
"""

from __future__ import annotations

import os
import pickle
import queue
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import CaseError

STATUS_COLOURS = {  # matches engine.STATUS order
    "open": (46, 160, 67), "diluting": (230, 145, 20), "shut": (200, 40, 40), "hung_up": (140, 70, 200)}
EVENT_LEVELS = {"shut_off": "WARN", "hang_up": "WARN", "not_drawn": "WARN", "dilution_entry": "INFO"}
METRICS = {"grade": "Grade", "dilution_pct": "Dilution %", "pct_column": "% of column"}  # series: view title


def require_rerun():
    """The rerun module, or a CaseError (exit status 2) saying how to install it."""
    try:
        import rerun as rr
    except ImportError as exc:  # pragma: no cover - the dev install has it
        raise CaseError("rerun-sdk", "live streaming needs the Rerun SDK: pip install 'caveflow[rerun]'") from exc
    return rr


def grid_mesh(n_i: int, n_j: int) -> np.ndarray:
    """Triangle indices (two per cell) of a regular n_i x n_j vertex grid, row-major."""
    a = (np.arange(n_i - 1)[:, None] * n_j + np.arange(n_j - 1)[None, :]).ravel()
    return np.concatenate([np.stack([a, a + n_j, a + 1], 1), np.stack([a + 1, a + n_j, a + n_j + 1], 1)]).astype(np.uint32)


def blueprint():
    """The layout the viewer opens on: the cave in 3D on the left; grade, dilution and the
    event log on the right."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/cave", name="Cave"),
            rrb.Vertical(
                *(rrb.TimeSeriesView(origin=f"/series/{metric}", name=title) for metric, title in METRICS.items()),
                rrb.TextLogView(origin="/events", name="Events"),
                row_shares=[2, 2, 1, 2],
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(state="collapsed"),
        collapse_panels=False,
    )


def open_stream(application_id: str, *, spawn: bool = False, save: str | Path | None = None,
                connect: str | None = None):
    """A Rerun recording stream with its sink(s): a spawned viewer, an .rrd file, a running
    viewer at a gRPC URL (rerun+http://host:9876/proxy). The blueprint goes with each."""
    rr = require_rerun()
    stream = rr.RecordingStream(application_name(application_id))
    bp = blueprint()
    if save is not None:
        path = Path(save)
        if path.parent and not path.parent.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
        stream.save(path, default_blueprint=bp)
    if connect is not None:
        stream.connect_grpc(connect, default_blueprint=bp)
    if spawn:
        require_display()
        try:
            url = spawn_viewer()
        except (OSError, TimeoutError) as exc:  # no viewer binary, it did not start listening
            raise CaseError("--rerun", f"could not start the Rerun viewer: {exc}. Record headless "
                            "with --rerun-save FILE.rrd and open it later with `rerun FILE.rrd`") from exc
        stream.connect_grpc(url, default_blueprint=bp)
    return stream


VIEWER_PORT = 9876  # Rerun's own default


def spawn_viewer(port: int = VIEWER_PORT, timeout_s: float = 20.0) -> str:
    """Start a Rerun viewer listening on loopback only, or find one already listening on
    `port` there; return its gRPC URL. The SDK's own `spawn` starts the viewer with its
    default bind address, every interface (0.0.0.0), which would let anyone on the network
    stream into it; this passes `--bind 127.0.0.1`. The viewer binary comes with the SDK,
    beside this interpreter: found even when the environment is not activated."""
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    if _listening(port):
        return url
    here = str(Path(sys.executable).parent)
    exe = shutil.which("rerun") or shutil.which("rerun", path=here)
    if exe is None:
        raise OSError("no `rerun` executable (pip install 'caveflow[rerun]')")
    subprocess.Popen([exe, "--port", str(port), "--bind", "127.0.0.1", "--memory-limit", "75%",
                      "--expect-data-soon"], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                     stderr=subprocess.DEVNULL, start_new_session=True)  # outlives the run, as rr.spawn's does
    deadline = time.monotonic() + timeout_s
    while not _listening(port):
        if time.monotonic() > deadline:
            raise TimeoutError(f"the viewer was not listening on 127.0.0.1:{port} after {timeout_s:g} s")
        time.sleep(0.1)
    return url


def _listening(port: int) -> bool:
    """Is something listening on 127.0.0.1:`port`?"""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


def require_display() -> None:
    """A CaseError (exit status 2) when there is no display to spawn the viewer on."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise CaseError("--rerun", "no display to open the Rerun viewer on (neither DISPLAY nor "
                        "WAYLAND_DISPLAY is set). Record headless with --rerun-save FILE.rrd, or stream to a "
                        "viewer elsewhere with --rerun-connect URL")


def application_name(name: str) -> str:
    """`caveflow-<name>` with only letters, digits, '-' and '_' (what Rerun accepts as is)."""
    return "caveflow-" + re.sub(r"[^A-Za-z0-9_-]+", "-", name).strip("-")


def event_lines(drawpoints, kinds, values, details) -> tuple[list[str], list[str]]:
    """The event log's text and level of each event (live and `view` alike)."""
    text = [f"{d}: {k.replace('_', ' ')} ({float(v):.4g}) {t}" for d, k, v, t in
            zip(drawpoints, kinds, values, details, strict=True)]
    return text, [EVENT_LEVELS.get(k, "DEBUG") for k in kinds]


def log_grid_box(rr, st, lower, size, label: str) -> None:
    """The block model's extent (m), a grey box, static."""
    st.log("cave/grid", rr.Boxes3D(mins=[lower], sizes=[size], colors=[(150, 150, 150)], labels=[label]), static=True)


def log_drawpoints_static(rr, st, xyz: np.ndarray, ids: Sequence[str], radii: np.ndarray) -> None:
    """The drawpoints' positions, labels and the status legend (static: only status changes)."""
    st.log("cave/drawpoints", rr.AnnotationContext(
        [(code, name.replace("_", " "), colour) for code, (name, colour) in enumerate(STATUS_COLOURS.items())]),
        static=True)
    st.log("cave/drawpoints", rr.Points3D(np.asarray(xyz, np.float32), radii=np.asarray(radii, np.float32),
                                          labels=list(ids)), static=True)


class FrameWriter:
    """Logs a sink's start, frames and events to an open recording `stream`. A stream that
    fails (a viewer went away, nothing listens at the URL) costs the live view, never the
    run: one warning, and nothing more is logged."""

    def __init__(self, stream) -> None:
        self.rr = require_rerun()
        self.stream = stream
        self.failed = False
        self.dates: dict = {}

    def start(self, name: str, ids: list[str], dates: dict, lower, size, dp_xyz: np.ndarray, radii: np.ndarray,
              voxel_radius: float, surface_ij: tuple[int, int], sx: np.ndarray, sy: np.ndarray) -> None:
        """The static part: axes, the grid's box (m), drawpoint positions (m), labels and
        legend, the surface's triangles (`surface_ij` vertices a side), the voxel radius (m)
        and the series' names. `dates`: shift -> datetime64 of the `date` time line."""
        rr, st = self.rr, self.stream
        self.ids, self.dates, self.sx, self.sy = list(ids), dates, sx, sy
        st.log("cave", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        log_grid_box(rr, st, lower, size, name)
        log_drawpoints_static(rr, st, dp_xyz, ids, radii)
        # the surface's topology never changes: its triangles are static, each frame moves the vertices
        st.log("cave/surface", rr.Mesh3D.from_fields(triangle_indices=grid_mesh(*surface_ij)), static=True)
        st.log("cave/moved", rr.Points3D.from_fields(radii=np.float32(voxel_radius)), static=True)
        for metric in METRICS:
            st.log(f"series/{metric}", rr.SeriesLines(names=list(ids), widths=1.0), static=True)

    def frame(self, shift: int, status: np.ndarray, last: dict[str, np.ndarray], xyz: np.ndarray,
              colours: np.ndarray, zs: np.ndarray, surface_colour: np.ndarray) -> None:
        """One frame at `shift`: drawpoint status codes, each series' last values, the moved
        cells' centres (m) and colours, the surface heights (m) and colours."""
        rr, st = self.rr, self.stream
        st.set_time("shift", sequence=int(shift))
        date = self.dates.get(int(shift))
        if date is not None:
            st.set_time("date", timestamp=date)
        st.log("cave/drawpoints", rr.Points3D.from_fields(class_ids=status))
        for metric in METRICS:
            st.log(f"series/{metric}", rr.Scalars(last[metric]))
        st.log("cave/moved", rr.Points3D.from_fields(positions=xyz, colors=colours))
        st.log("cave/surface", rr.Mesh3D.from_fields(vertex_positions=np.stack([self.sx, self.sy, zs], 1),
                                                     vertex_colors=surface_colour))

    def events(self, events: list[tuple[int, int, str, float, str]]) -> None:
        """Events in one batch (`send_columns`), each at its own shift (and date): a case with
        tens of thousands of hang-ups would spend seconds logging them one by one. `events`:
        the run's (shift, drawpoint index into `start`'s ids, kind, value, detail)."""
        rr = self.rr
        ids = self.ids
        shifts, drawpoints, kinds, values, details = zip(*events, strict=True)
        text, level = event_lines([ids[d] for d in drawpoints], kinds, values, details)
        times = [rr.TimeColumn("shift", sequence=np.asarray(shifts, np.int64))]
        if self.dates:
            dates = [self.dates.get(int(v)) for v in shifts]
            if all(d is not None for d in dates):
                times.append(rr.TimeColumn("date", timestamp=np.array(dates, "datetime64[ns]")))
        self.stream.send_columns("events", indexes=times, columns=rr.TextLog.columns(text=text, level=level))

    def flush(self) -> None:
        if self.failed:
            return
        try:
            self.stream.flush()
        except RuntimeError as exc:
            self.failed = True
            warnings.warn(f"rerun: the live stream failed ({exc}); the run goes on and writes its outputs",
                          stacklevel=2)

    def finish(self) -> None:
        """Nothing to do here: this stream is finished by `close`."""

    def close(self) -> None:
        """Flush, and close the stream's sinks (an .rrd file gets its footer)."""
        self.flush()
        self.stream.disconnect()


class ProcessWriter:
    """A `FrameWriter` in a child process (`python -m caveflow.core.live.rerun_log`), for
    `--rerun-save` and `--rerun-connect`: the child imports the SDK and logs while the engine
    runs here. It is started before the case is read: importing the SDK and Rerun's set-up on
    its first log call (a second or more of CPU, paid once per process: `warm_up`) then run while
    this process reads the case and loads its kernel, on one core of two, instead of beside
    the walk. `open` names the recording once the case is known; each call is pickled on the
    engine's thread and its bytes written down the pipe by a thread of this process, so a
    frame costs the engine thread only the time to take and pickle its arrays. A child that
    fails warns, and the run goes on; `close()` waits for the child to finish the recording,
    `cancel()` stops a child that was never opened."""

    def __init__(self) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "caveflow.core.live.rerun_log"], stdin=subprocess.PIPE,
                                     bufsize=0)
        _widen_pipe(self.proc.stdin.fileno())
        self.calls: queue.SimpleQueue = queue.SimpleQueue()
        self.broken = False
        self.opened = False
        self.finished = False
        self.pump = threading.Thread(target=self._pump, name="caveflow-rerun-pipe", daemon=True)
        self.pump.start()

    def _send(self, call: tuple) -> None:
        """Pickle `call` here (a frame is a few arrays) and queue the bytes for the pipe's
        thread. Pickled on that thread instead, every chunk it wrote took the interpreter
        lock back from the engine's thread (`benchmarks/run.py --only rerun` measures it)."""
        self.calls.put(pickle.dumps(call, protocol=pickle.HIGHEST_PROTOCOL))

    def _pump(self) -> None:
        """Write the queued bytes down the pipe: one `os.write` per frame where the pipe has
        room (the lock is released while it waits), so this thread rarely wants the lock."""
        fd = self.proc.stdin.fileno()
        while (blob := self.calls.get()) is not None:
            if self.broken:
                continue
            view = memoryview(blob)
            try:
                while view:
                    view = view[os.write(fd, view):]
            except (BrokenPipeError, OSError):
                self.broken = True  # the child is gone; close() says why
        try:
            self.proc.stdin.close()
        except (BrokenPipeError, OSError):
            self.broken = True

    def open(self, application_id: str, *, save: str | Path | None = None, connect: str | None = None) -> None:
        """Open the recording (see `open_stream`) in the child."""
        self.opened = True
        self._send(("open", (application_id, None if save is None else str(save), connect)))

    def start(self, *args) -> None:
        self._send(("start", args))

    def frame(self, *args) -> None:
        self._send(("frame", args))

    def events(self, *args) -> None:
        self._send(("events", args))

    def flush(self) -> None:
        """Nothing to do here: the child flushes when the run is over."""

    def finish(self) -> None:
        """No more calls: the child ends the recording (its footer) while this process goes on."""
        if not self.finished:
            self.finished = True
            self.calls.put(None)

    def close(self) -> None:
        """Finish, and wait for the child to have written the whole recording."""
        self.finish()
        self.pump.join()
        code = self.proc.wait()
        if code != 0 or self.broken:
            warnings.warn(f"rerun: the recording process ended with status {code}; the run's outputs are "
                          "written as usual, the recording may be incomplete", stacklevel=2)

    def cancel(self) -> None:
        """The run stopped before a recording was opened: stop the child, which has written nothing."""
        self.finish()
        self.proc.kill()
        self.proc.wait()
        self.pump.join()


PIPE_BYTES = 1 << 20  # Linux's default most for an unprivileged process (fs.pipe-max-size)


def _widen_pipe(fd: int) -> None:
    """Give the pipe to the child room for a few frames (Linux: 64 KiB by default; a frame
    is up to 400 KB: 20,000 moved cells and a 120 x 120 surface), so a frame is one write and the child, which logs
    only on idle CPU, can fall behind by a few frames without the pipe's thread waiting."""
    try:
        import fcntl
    except ImportError:  # Windows
        return
    if not hasattr(fcntl, "F_SETPIPE_SZ"):  # not Linux
        return
    try:
        fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
    except OSError:
        pass  # a lower limit: the pipe's thread then writes a frame in more pieces


def warm_up() -> None:
    """Import the SDK and pay Rerun's one-off set-up (on the first log call of a process,
    whatever the stream) on a throw-away in-memory stream."""
    rr = require_rerun()
    import rerun.blueprint  # noqa: F401  (the blueprint is sent when the recording opens)

    st = rr.RecordingStream("caveflow-warm-up")
    memory = st.memory_recording()
    xyz, rgb = np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8)
    st.set_time("shift", sequence=0)
    st.log("p", rr.Points3D.from_fields(positions=xyz, colors=rgb, class_ids=np.zeros(1, np.uint16)))
    st.log("s", rr.Scalars(np.zeros(1)))
    st.log("m", rr.Mesh3D.from_fields(vertex_positions=xyz, vertex_colors=rgb))
    st.send_columns("e", indexes=[rr.TimeColumn("shift", sequence=np.zeros(1, np.int64))],
                    columns=rr.TextLog.columns(text=["warm-up"], level=["INFO"]))
    st.flush()
    memory.drain_as_bytes()  # dropped undrained, the sink warns on stderr
    st.disconnect()


def _below_the_engine() -> None:
    """Run this process only on CPU time the engine leaves idle: Linux's SCHED_IDLE class
    (below nice 19), else nice 19. Where both want a core the replay comes first; the frames
    wait in the pipe, and are logged in the engine's single-threaded stretches (its per-shift
    Python, its start-up, the outputs being written)."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        return
    except (AttributeError, OSError):
        pass
    try:
        os.nice(19)
    except (AttributeError, OSError):
        pass


def main(argv: Sequence[str] | None = None) -> int:
    """The child of `ProcessWriter`: warm up, wait for the recording's name, open it, then log
    the pickled calls read from stdin until it closes. Closed before it was opened (the run
    stopped on bad input), it writes nothing and exits 0."""
    import argparse

    argparse.ArgumentParser(prog="python -m caveflow.core.live.rerun_log",
                            description="caveflow's Rerun logging process; reads pickled calls on stdin").parse_args(argv)
    source = sys.stdin.buffer
    _below_the_engine()
    try:
        warm_up()
    except Exception as exc:  # open_stream reports it below, where the parent hears of it
        print(f"caveflow rerun: warm-up failed: {exc}", file=sys.stderr)
    try:
        name, (application_id, save, connect) = pickle.load(source)
    except EOFError:
        return 0
    assert name == "open", name
    try:
        writer = FrameWriter(open_stream(application_id, save=save, connect=connect))
    except Exception as exc:  # the parent warns; the run goes on
        print(f"caveflow rerun: could not open the recording: {exc}", file=sys.stderr)
        return 1
    try:
        while True:
            try:
                name, call_args = pickle.load(source)
            except EOFError:
                break
            if not writer.failed:
                getattr(writer, name)(*call_args)
    finally:
        writer.close()
    return 1 if writer.failed else 0


if __name__ == "__main__":
    sys.exit(main())
