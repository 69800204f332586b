"""Load: 100 clients polling ``status`` and ``snapshot`` (with images) and subscribed to events
while 20 kHz runs acquire, through a daemon child process.

The daemon runs on the shipped sim config (128 x 128, 20 kHz) with the bench on its
**realtime** clock, so a run acquires at 20 kHz of wall-clock time while the clients load the
daemon (on the fast clock the bench would only slow down under load, and nothing could be
late), and ``socket.max_clients`` raised to 128.  ``--small`` uses the 32 x 32 config of the
SIGKILL series instead.  Each run is a track run of the longest plan (2000 frames x 10
patterns = 1.0 s at 20 kHz at 128 x 128) with the stage carrying the object across the FOV.

Clients (``--clients``, 100) are spread over ``--procs`` processes, each an asyncio loop with
one connection per client: subscribe, then until told to stop, every ``--period`` seconds
(0.1, the snapshot period: a live viewer) ``status`` then ``snapshot`` with images, each
timed from the request's send to its answer's last byte.  The big snapshot answers are not
parsed whole (the load generator shares the daemon's two cores): the head gives the state and
the snapshot's ``seq``, every 25th is parsed in full and checked.  Every notification is parsed
and counted.

Reported: latency p50/p99 of ``snapshot`` and ``status`` (all calls, and those answered while a
run was acquiring), answers and events per client, calls that failed, samples lost (stored vs
the plan, and vs what the DAQ fake delivered: its delivery tap), and from the daemon's
``status.snapshot`` counters over the load: snapshots computed (one reconstruction each),
encoded, and answers served, i.e. encodings per snapshot and answers per encoding.  Last line
``{"clients", "snapshot_p50_ms", "snapshot_p99_ms", "status_p50_ms", "samples_lost",
"encodes_per_snapshot", ...}``.

    python bench/load.py [--clients 100] [--runs 3] [--procs 2] [--small]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _common import emit  # noqa: E402
from soak import Tap, soak_config, tapped_daemon  # noqa: E402

from fsitrack.sim.daq_interpreter import samples_digest  # noqa: E402
from fsitrack.store.store import RunStore  # noqa: E402

WAIT = 120.0  # failure guard for every answer, not a threshold
_HEAD = re.compile(rb'^\{"jsonrpc":"2\.0","id":(\d+),')
_STATE = re.compile(rb'"result":\{"state":"(\w+)"')
_SEQ = re.compile(rb'"seq":(\d+)')
_EVENT = b'{"jsonrpc":"2.0","method":"event"'
IMAGES_BYTES = 4096  # a snapshot answer longer than this carries the image and edges


def load_config(tmp: Path, small: bool = False, max_clients: int = 128) -> Path:
    """The soak's config (shipped sim config, or 32 x 32) on the realtime clock, ``max_clients`` raised."""
    cfg = soak_config(tmp, full=not small)
    text = cfg.read_text()
    for old, new in [('clock = "fast"', 'clock = "realtime"'),
                     ('mode = "0600"                # only this user',
                      f'mode = "0600"                # only this user\nmax_clients = {max_clients}')]:
        assert old in text, old
        text = text.replace(old, new, 1)
    cfg.write_text(text)
    return cfg


def track_request(conf) -> dict:
    """The longest plan, the stage carrying the object across the FOV while it acquires."""
    M = conf.optics.M
    frames = 514 if M <= 32 else 2000
    plan_s = frames * 10 / conf.optics.pattern_rate_hz
    b = conf.to_bench_dict()["stage_mapping"]
    out_mm = (M - b["offset_px"][0]) * b["mm_per_px"]  # the object's top-left leaves the FOV there
    return {"mode": "track", "frames": frames, "steps": 4,
            "stage": {"kind": "single_pass", "start_mm": 0.0, "end_mm": round(out_mm, 3),
                      "speed_mm_s": round(out_mm / plan_s, 3), "legs": 1}}


# ------------------------------------------------------------------ the clients (one process)
class _Conn:
    def __init__(self, reader, writer) -> None:
        self.reader, self.writer = reader, writer
        self.ids = iter(range(1, 1 << 62))
        self.waiting: dict[int, asyncio.Future] = {}
        self.events: dict[str, int] = {}
        self.closed_runs: list[str] = []

    async def pump(self) -> None:
        """Every line the daemon sends: answers to their waiting call, notifications counted."""
        while True:
            try:
                line = await self.reader.readuntil(b"\n")
            except (asyncio.IncompleteReadError, ConnectionError):
                break
            if line.startswith(_EVENT):
                ev = json.loads(line)["params"]
                kind = ev.get("kind") or ev.get("type") or "?"
                self.events[kind] = self.events.get(kind, 0) + 1
                if kind == "run_closed":
                    self.closed_runs.append(ev.get("run_id"))
                continue
            m = _HEAD.match(line)
            fut = self.waiting.pop(int(m.group(1)), None) if m else None
            if fut is not None and not fut.done():
                fut.set_result((time.perf_counter(), line))
        for fut in self.waiting.values():
            if not fut.done():
                fut.set_exception(ConnectionError("the daemon closed the connection"))

    async def call(self, method: str, params: dict | None = None) -> tuple[float, bytes]:
        id_ = next(self.ids)
        fut = asyncio.get_running_loop().create_future()
        self.waiting[id_] = fut
        req = {"jsonrpc": "2.0", "id": id_, "method": method, **({"params": params} if params else {})}
        t0 = time.perf_counter()
        self.writer.write(json.dumps(req, separators=(",", ":")).encode() + b"\n")
        t1, line = await asyncio.wait_for(fut, WAIT)
        return t1 - t0, line


async def _client(path: str, k: int, period: float, stop: asyncio.Event, ready, out: dict) -> None:
    reader, writer = await asyncio.open_unix_connection(path, limit=64 << 20)
    conn = _Conn(reader, writer)
    pump = asyncio.get_running_loop().create_task(conn.pump())
    rec = {"status": [], "snapshot": [], "snapshot_img": [], "snapshot_acq": [], "status_acq": [],
           "errors": 0, "bad": 0, "checked": 0, "seqs": set(), "bytes": 0}
    try:
        _, line = await conn.call("subscribe")
        assert b'"subscribed":true' in line, line
        ready()
        await asyncio.sleep(random.Random(k).uniform(0, period))  # the clients' polls spread over a period
        n = 0
        while not stop.is_set():
            t_next = time.perf_counter() + period
            try:
                dt, line = await conn.call("status")
                st = json.loads(line)["result"]["state"]
                rec["status"].append(dt)
                if st == "acquiring":
                    rec["status_acq"].append(dt)
                dt, line = await conn.call("snapshot", {"images": True})
                m, q = _STATE.search(line, 0, 200), _SEQ.search(line, 0, 2000)
                ok = m is not None and line.endswith(b"}}\n")
                if ok:
                    rec["snapshot"].append(dt)
                    rec["bytes"] += len(line)
                    rec["seqs"].add(int(q.group(1)) if q else -1)
                    if len(line) > IMAGES_BYTES:  # the answer carries the images
                        rec["snapshot_img"].append(dt)
                        if m.group(1) == b"acquiring":
                            rec["snapshot_acq"].append(dt)
                n += 1
                if ok and n % 25 == 0:  # parsed in full now and then: the spliced answer is valid JSON
                    snap = json.loads(line)["result"]
                    ok = snap["state"] == m.group(1).decode() and snap.get("seq", -1) == (
                        int(q.group(1)) if q else -1)
                    if snap.get("image") is not None:
                        ok = ok and np.asarray(snap["image"]).ndim == 2
                    rec["checked"] += 1
                rec["bad"] += not ok
            except (TimeoutError, ConnectionError, KeyError, ValueError, TypeError, AttributeError):
                rec["errors"] += 1  # counted, and the client goes on polling
            await asyncio.sleep(max(0.0, t_next - time.perf_counter()))
    finally:
        writer.close()
        pump.cancel()
        rec["events"] = dict(conn.events)
        rec["closed_runs"] = list(conn.closed_runs)
        rec["seqs"] = len(rec["seqs"])
        out[k] = rec


def client_group(path: str, ks: list[int], period: float) -> dict:
    """One process's clients (``load.py --client-group``): prints ``READY`` once every client is
    subscribed, polls until a line (or EOF) comes on stdin, returns the records by client."""
    out: dict = {}

    async def main() -> None:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        ready = [0]

        def one_ready() -> None:
            ready[0] += 1
            if ready[0] == len(ks):
                print("READY", flush=True)

        threading.Thread(target=lambda: (sys.stdin.readline(), loop.call_soon_threadsafe(stop.set)),
                         daemon=True).start()
        await asyncio.gather(*(_client(path, k, period, stop, one_ready, out) for k in ks),
                             return_exceptions=True)

    asyncio.run(main())
    return out


def _spawn_group(path: str, ks: list[int], period: float) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--client-group", path,
                             "--ks", ",".join(map(str, ks)), "--period", str(period)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)


# ------------------------------------------------------------------ the load
def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) * 1e3 if values else float("nan")


def load(tmp: Path, clients: int = 100, runs: int = 3, procs: int = 2, period: float = 0.1,
         small: bool = False, progress=None) -> dict:
    """Run the load in ``tmp``; returns the figures and the per-client records."""
    from fsitrack.config import load_config as read_config

    cfg = load_config(tmp, small=small, max_clients=max(128, clients + 8))
    conf = read_config(cfg)
    req = track_request(conf)
    tap = Tap(tmp / "daq-tap.jsonl")
    d = tapped_daemon(cfg, tap)
    say = progress or (lambda s: None)
    groups = [g for g in (list(range(clients))[i::procs] for i in range(procs)) if g]
    ps: list[subprocess.Popen] = []
    store = RunStore(tmp / "state")
    run_rows = []
    results: dict = {}
    try:
        ps = [_spawn_group(str(d.socket), ks, period) for ks in groups]
        for p in ps:
            if p.stdout.readline().strip() != "READY":
                raise RuntimeError("a client process did not get its clients connected and subscribed")
        say(f"{clients} clients connected and subscribed")
        with d.client(timeout=WAIT) as c:
            before = c.call("status").get("snapshot") or {}  # {} on a daemon without the counters
            t0, cpu0 = time.monotonic(), cpu_seconds(d.proc.pid)
            run_rows = run_and_check(c, req, tap, store, runs, say)
            time.sleep(2 * period)  # the last run_closed reaches every client
            wall, cpu = time.monotonic() - t0, cpu_seconds(d.proc.pid) - cpu0
            after = c.call("status").get("snapshot") or {}
    finally:
        for p in ps:
            try:
                out, _ = p.communicate("stop\n", timeout=WAIT)
            except subprocess.TimeoutExpired:
                p.kill()
                out, _ = p.communicate()
            lines = out.strip().splitlines()
            if p.returncode == 0 and lines:
                results.update({int(k): v for k, v in json.loads(lines[-1]).items()})
        rc = d.stop()
    return {"figures": figures(results, run_rows, before, after, wall, clients, rc, cpu),
            "clients": results, "runs": run_rows}


def run_and_check(c, req: dict, tap: Tap, store: RunStore, runs: int, say) -> list[dict]:
    """``runs`` runs of ``req`` one after the other through client ``c``; per run what was
    stored against the plan and against what the DAQ fake delivered (its tap)."""
    L = req["frames"] * 10
    rows = []
    for i in range(runs):
        run_id = c.call("run.start", **req)["run_id"]
        while True:
            s = c.call("status")
            if s["state"] == "idle" and (s["last_result"] or {}).get("run_id") == run_id:
                break
            time.sleep(0.05)
        res = s["last_result"]
        recs = tap.new()
        samples = store.read_samples(run_id)
        ext = [r for r in recs if r["clock"] == "external"]
        acq = ext[-1] if ext else {"samples": 0, "sha256": ""}
        row = {"run_id": run_id, "status": res["status"], "reason": res["reason"], "expected": L,
               "stored": int(samples.size), "delivered": int(acq["samples"]),
               "match": samples.size == acq["samples"] and samples_digest(samples) == acq["sha256"],
               # the acquisition loop's longest block (storage + pipeline, lock wait included)
               # and its longest wait for the pipeline's lock, from the run's stop record
               "loop_max_ms": res.get("acquisition_loop_max_ms"),
               "lock_wait_max_ms": res.get("pipeline_lock_wait_max_ms")}
        row["lost"] = max(0, L - row["stored"]) + max(0, row["delivered"] - row["stored"])
        rows.append(row)
        say(f"run {i + 1}/{runs} {run_id}: {res['status']} ({res['reason']}), "
            f"{row['stored']}/{L} samples stored, {row['delivered']} delivered")
    return rows


# ------------------------------------------------------------------ the live view's load
async def _ws_client(url: str, stop: asyncio.Event, ready, out: dict) -> None:
    """One browser's WebSocket: every binary live image frame counted, its delay from the
    snapshot's publication (the daemon's time.time()) to its arrival here."""
    import aiohttp

    from fsitrack.view.frames import decode

    rec = {"frames": 0, "seqs": set(), "delay_s": [], "texts": 0, "results": set()}
    async with aiohttp.ClientSession() as s, s.ws_connect(url) as ws:
        ready()
        while not stop.is_set():
            try:
                msg = await ws.receive(timeout=0.2)
            except TimeoutError:
                continue
            if msg.type == aiohttp.WSMsgType.BINARY:
                f = decode(msg.data)
                if f.kind == "image":
                    rec["frames"] += 1
                    rec["seqs"].add(f.seq)
                    rec["delay_s"].append(time.time() - f.t)
            elif msg.type == aiohttp.WSMsgType.TEXT:
                rec["texts"] += 1
                if msg.data.startswith('{"type":"result"'):
                    rec["results"].add(json.loads(msg.data)["run_id"])
            else:
                break
    rec["seqs"] = sorted(rec["seqs"])
    rec["results"] = sorted(rec["results"])
    out[len(out)] = rec


def view_load(tmp: Path, clients: int = 20, runs: int = 3, small: bool = False, progress=None) -> dict:
    """``clients`` WebSocket clients of one ``fsitrack view`` server (on a thread of this process,
    as a browser's server would be) following the daemon child while ``runs`` runs acquire,
    after ``runs`` baseline runs with no view and no client (the acquisition loop's stall
    without them)."""
    from fsitrack.config import load_config as read_config
    from fsitrack.view.serve import ViewThread

    cfg = load_config(tmp, small=small)
    req = track_request(read_config(cfg))
    tap = Tap(tmp / "daq-tap.jsonl")
    d = tapped_daemon(cfg, tap)
    say = progress or (lambda s: None)
    store = RunStore(tmp / "state")
    out: dict = {}
    view = ViewThread(str(d.socket), port=0)
    try:
        # the baseline: the same runs with no view and no client, for the acquisition loop's stall
        with d.client(timeout=WAIT) as c:
            base_rows = run_and_check(c, req, tap, store, runs, lambda s: say("baseline, no client: " + s))
        url = view.start().replace("http://", "ws://").replace("/?", "/ws?")
        loop = asyncio.new_event_loop()
        stop = asyncio.Event()
        n_ready = threading.Semaphore(0)

        async def clients_main() -> None:
            await asyncio.gather(*(_ws_client(url, stop, n_ready.release, out) for _ in range(clients)))

        th = threading.Thread(target=loop.run_until_complete, args=(clients_main(),), daemon=True)
        th.start()
        for _ in range(clients):
            if not n_ready.acquire(timeout=WAIT):
                raise RuntimeError("the WebSocket clients did not connect")
        say(f"{clients} WebSocket clients of the view connected")
        with d.client(timeout=WAIT) as c:
            t0, cpu0 = time.monotonic(), cpu_seconds(d.proc.pid)
            run_rows = run_and_check(c, req, tap, store, runs, say)
            time.sleep(1.0)  # the last result reaches every client
            wall, cpu = time.monotonic() - t0, cpu_seconds(d.proc.pid) - cpu0
        hub = view.server.hub.stats()
        feed = dict(view.server.feed.stats)
        loop.call_soon_threadsafe(stop.set)
        th.join(WAIT)
    finally:
        view.stop()
        rc = d.stop()
    frames = [r["frames"] for r in out.values()]
    delays = [x for r in out.values() for x in r["delay_s"]]
    run_ids = {r["run_id"] for r in run_rows}
    return {"view_clients": clients, "clients_reporting": len(out), "runs": len(run_rows),
            "runs_success": sum(r["status"] == "success" for r in run_rows), "wall_s": wall,
            "daemon_cpu_s": cpu, "feed_snapshots": feed["snapshots"],
            "frames_per_client_min": min(frames, default=0), "frames_per_client_max": max(frames, default=0),
            "clients_missing_a_snapshot": sum(set(r["seqs"]) != set(out[0]["seqs"]) for r in out.values()),
            "clients_with_every_result": sum(run_ids <= set(r["results"]) for r in out.values()),
            "view_dropped": hub["dropped"],
            "delay_p50_ms": pct(delays, 50), "delay_p99_ms": pct(delays, 99),
            "samples_expected": sum(r["expected"] for r in run_rows),
            "samples_stored": sum(r["stored"] for r in run_rows),
            "samples_delivered": sum(r["delivered"] for r in run_rows),
            "samples_lost": sum(r["lost"] for r in run_rows),
            "runs_mismatched": sum(not r["match"] for r in run_rows), "daemon_exit_code": rc,
            # the acquisition loop's longest block (storage + pipeline) and longest wait for the
            # pipeline's lock, from the runs' stop records: with the clients, and the baseline
            "loop_max_ms": _max(run_rows, "loop_max_ms"),
            "lock_wait_max_ms": _max(run_rows, "lock_wait_max_ms"),
            "baseline_runs": len(base_rows), "baseline_loop_max_ms": _max(base_rows, "loop_max_ms"),
            "baseline_lock_wait_max_ms": _max(base_rows, "lock_wait_max_ms"),
            "baseline_samples_lost": sum(r["lost"] for r in base_rows),
            "baseline_runs_mismatched": sum(not r["match"] for r in base_rows)}


def _max(rows: list[dict], key: str) -> float | None:
    return max((r[key] for r in rows if r.get(key) is not None), default=None)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of ``pid`` so far (/proc/PID/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def figures(results: dict, run_rows: list[dict], before: dict, after: dict, wall: float, clients: int,
            rc: int | None, cpu_s: float = float("nan")) -> dict:
    allv = {k: [x for r in results.values() for x in r[k]]
            for k in ("status", "snapshot", "snapshot_img", "status_acq", "snapshot_acq")}
    per_client_answers = [len(r["status"]) + len(r["snapshot"]) for r in results.values()]
    per_client_events = [sum(r["events"].values()) for r in results.values()]
    run_ids = [r["run_id"] for r in run_rows]
    delta = {k: after.get(k, 0) - before.get(k, 0) for k in ("computed", "snapshots", "encodes", "served")}
    return {
        "clients": clients, "clients_reporting": len(results), "runs": len(run_rows),
        "runs_success": sum(r["status"] == "success" for r in run_rows), "wall_s": wall,
        "snapshot_p50_ms": pct(allv["snapshot_img"], 50), "snapshot_p99_ms": pct(allv["snapshot_img"], 99),
        "snapshot_any_p50_ms": pct(allv["snapshot"], 50), "snapshot_any_p99_ms": pct(allv["snapshot"], 99),
        "snapshot_acq_p50_ms": pct(allv["snapshot_acq"], 50),
        "snapshot_acq_p99_ms": pct(allv["snapshot_acq"], 99),
        "status_p50_ms": pct(allv["status"], 50), "status_p99_ms": pct(allv["status"], 99),
        "status_acq_p50_ms": pct(allv["status_acq"], 50), "status_acq_p99_ms": pct(allv["status_acq"], 99),
        "snapshot_calls": len(allv["snapshot"]), "snapshot_calls_images": len(allv["snapshot_img"]),
        "snapshot_calls_acquiring": len(allv["snapshot_acq"]),
        "snapshot_mb_sent": sum(r["bytes"] for r in results.values()) / 1e6,
        "status_calls": len(allv["status"]), "status_calls_acquiring": len(allv["status_acq"]),
        "daemon_cpu_s": cpu_s,
        "answers_per_client_min": min(per_client_answers, default=0),
        "answers_per_client_median": statistics.median(per_client_answers) if per_client_answers else 0,
        "events_per_client_min": min(per_client_events, default=0),
        "events_per_client_median": statistics.median(per_client_events) if per_client_events else 0,
        "events_per_client_max": max(per_client_events, default=0),
        "clients_with_every_run_closed": sum(set(run_ids) <= set(r["closed_runs"]) for r in results.values()),
        "call_errors": sum(r["errors"] for r in results.values()),
        "bad_answers": sum(r["bad"] for r in results.values()),
        "answers_checked_in_full": sum(r["checked"] for r in results.values()),
        "samples_expected": sum(r["expected"] for r in run_rows),
        "samples_stored": sum(r["stored"] for r in run_rows),
        "samples_delivered": sum(r["delivered"] for r in run_rows),
        "samples_lost": sum(r["lost"] for r in run_rows),
        "runs_mismatched": sum(not r["match"] for r in run_rows),
        "snapshots_computed": delta["computed"], "snapshots_served_distinct": delta["snapshots"],
        "encodes": delta["encodes"], "snapshot_answers": delta["served"],
        "encodes_per_snapshot": delta["encodes"] / delta["snapshots"] if delta["snapshots"] else 0.0,
        "answers_per_encode": delta["served"] / delta["encodes"] if delta["encodes"] else 0.0,
        "daemon_exit_code": rc,
        "acquisition_loop_max_ms": _max(run_rows, "loop_max_ms"),
        "pipeline_lock_wait_max_ms": _max(run_rows, "lock_wait_max_ms"),
    }


def main(argv: list[str] | None = None) -> int:
    if argv is None and "--client-group" in sys.argv:  # a client process of load()
        i = sys.argv.index
        path, ks = sys.argv[i("--client-group") + 1], [int(k) for k in sys.argv[i("--ks") + 1].split(",")]
        print(json.dumps(client_group(path, ks, float(sys.argv[i("--period") + 1]))))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clients", type=int, default=100)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--procs", type=int, default=2, help="client processes")
    ap.add_argument("--period", type=float, default=0.1, help="each client's poll period (s)")
    ap.add_argument("--small", action="store_true", help="the 32 x 32 config (default 128 x 128)")
    ap.add_argument("--dir", type=Path, default=None)
    ap.add_argument("--view", type=int, default=0, metavar="N",
                    help="instead: N WebSocket clients of one `fsitrack view` server (the live view's load)")
    a = ap.parse_args(argv)
    tmp = Path(a.dir) if a.dir else Path(tempfile.mkdtemp(prefix="fsitrack-load-"))
    tmp.mkdir(parents=True, exist_ok=True)
    if a.view:
        try:
            f = view_load(tmp, a.view, a.runs, a.small,
                          progress=lambda s: print(s, file=sys.stderr, flush=True))
        finally:
            if a.dir is None:
                shutil.rmtree(tmp, ignore_errors=True)
        print(f"{f['view_clients']} WebSocket clients of one view server; {f['runs']} runs "
              f"({f['runs_success']} success) in {f['wall_s']:.1f} s, bench on its realtime clock")
        print(f"live image frames per client: min {f['frames_per_client_min']}, max "
              f"{f['frames_per_client_max']} ({f['feed_snapshots']} snapshots fetched by the view's one "
              f"subscription); clients missing a snapshot another got: {f['clients_missing_a_snapshot']}; "
              f"dropped by the view's queues: {f['view_dropped']}; clients with every result: "
              f"{f['clients_with_every_result']}/{f['view_clients']}")
        print(f"snapshot publication -> frame received: p50 {f['delay_p50_ms']:.1f} ms, "
              f"p99 {f['delay_p99_ms']:.1f} ms; daemon CPU {f['daemon_cpu_s']:.1f} s")
        print(f"samples: {f['samples_expected']} expected, {f['samples_stored']} stored, "
              f"{f['samples_delivered']} delivered by the DAQ, {f['samples_lost']} lost, "
              f"{f['runs_mismatched']} runs not identical; daemon exit code {f['daemon_exit_code']}")
        print(f"acquisition loop, longest block: {f['loop_max_ms']} ms with the clients, "
              f"{f['baseline_loop_max_ms']} ms in {f['baseline_runs']} runs before, without a client "
              f"(longest wait for the pipeline's lock {f['lock_wait_max_ms']} ms, baseline "
              f"{f['baseline_lock_wait_max_ms']} ms; baseline samples lost {f['baseline_samples_lost']})")
        emit(f)
        ok = (f["samples_lost"] == 0 and f["runs_mismatched"] == 0 and f["runs_success"] == f["runs"]
              and f["baseline_samples_lost"] == 0)
        return 0 if ok else 1
    try:
        out = load(tmp, a.clients, a.runs, a.procs, a.period, a.small,
                   progress=lambda s: print(s, file=sys.stderr, flush=True))
    finally:
        if a.dir is None:
            shutil.rmtree(tmp, ignore_errors=True)
    f = out["figures"]
    print(f"{f['clients']} clients in {a.procs} processes, polling status + snapshot(images) every "
          f"{a.period:g} s, subscribed; {f['runs']} runs ({f['runs_success']} success) in "
          f"{f['wall_s']:.1f} s, bench on its realtime clock")
    print(f"{'':22} {'calls':>7} {'p50 ms':>8} {'p99 ms':>8}")
    for name, calls, key in (("snapshot, any", f["snapshot_calls"], "snapshot_any"),
                             ("snapshot with images", f["snapshot_calls_images"], "snapshot"),
                             ("  while acquiring", f["snapshot_calls_acquiring"], "snapshot_acq"),
                             ("status", f["status_calls"], "status"),
                             ("  while acquiring", f["status_calls_acquiring"], "status_acq")):
        print(f"{name:22} {calls:7d} {f[key + '_p50_ms']:8.2f} {f[key + '_p99_ms']:8.2f}")
    print(f"snapshot answers: {f['snapshot_mb_sent']:.0f} MB received by the clients; daemon CPU "
          f"{f['daemon_cpu_s']:.1f} s in {f['wall_s']:.1f} s ({f['daemon_cpu_s'] / f['wall_s']:.2f} cores)")
    print(f"answers per client: min {f['answers_per_client_min']}, median {f['answers_per_client_median']}; "
          f"events per client: min {f['events_per_client_min']}, median {f['events_per_client_median']}, "
          f"max {f['events_per_client_max']}; clients that saw every run close: "
          f"{f['clients_with_every_run_closed']}/{f['clients']}; failed calls {f['call_errors']}, "
          f"bad answers {f['bad_answers']} ({f['answers_checked_in_full']} parsed in full)")
    print(f"samples: {f['samples_expected']} expected, {f['samples_stored']} stored, "
          f"{f['samples_delivered']} delivered by the DAQ, {f['samples_lost']} lost, "
          f"{f['runs_mismatched']} runs not identical")
    print(f"snapshots: {f['snapshots_computed']} computed (one reconstruction each), "
          f"{f['snapshots_served_distinct']} served, {f['encodes']} encodings, "
          f"{f['snapshot_answers']} answers: "
          f"{f['encodes_per_snapshot']:.2f} encodings per snapshot, {f['answers_per_encode']:.1f} answers "
          f"per encoding; daemon exit code {f['daemon_exit_code']}")
    print(f"acquisition loop: longest block {f['acquisition_loop_max_ms']} ms, longest wait for the "
          f"pipeline's lock {f['pipeline_lock_wait_max_ms']} ms (while the clients polled snapshots)")
    emit({k: f[k] for k in ("clients", "snapshot_p50_ms", "snapshot_p99_ms", "status_p50_ms",
                            "status_p99_ms", "snapshot_acq_p50_ms", "snapshot_acq_p99_ms", "samples_lost",
                            "encodes_per_snapshot", "answers_per_encode", "events_per_client_min",
                            "call_errors", "daemon_cpu_s", "wall_s", "acquisition_loop_max_ms",
                            "pipeline_lock_wait_max_ms")})
    ok = (f["samples_lost"] == 0 and f["runs_mismatched"] == 0 and f["call_errors"] == 0
          and f["clients_with_every_run_closed"] == f["clients"] and f["runs_success"] == f["runs"])
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
