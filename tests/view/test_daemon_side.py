"""What the daemon gives the view: ``snapshot(encoding="f32")``, ``status.calibration``, the
``[view]`` section (the daemon serving the page, its token kept across restarts) and the
``fsitrack view`` command."""

from __future__ import annotations

import socket
import subprocess
import urllib.error
import urllib.request

import numpy as np
import pytest
from harness import FSITRACK, DaemonProcess, daemon_env
from view_harness import sim_config

from fsitrack.config import load_config
from fsitrack.daemon.rpc import RpcError
from fsitrack.daemon.service import Service
from fsitrack.io.calibration import Calibration, save_calibration
from fsitrack.view.frames import from_b64

WAIT = 120.0  # failure guard, not a threshold


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def get(url: str) -> int:
    try:
        with urllib.request.urlopen(url, timeout=30) as r:
            return r.status
    except urllib.error.HTTPError as e:
        return e.code


@pytest.fixture
def svc(tmp_path):
    return Service(load_config(sim_config(tmp_path, M=32, clock="fast")), cache_dir=tmp_path / "cache")


def test_the_f32_snapshot_holds_the_json_snapshots_images_as_float32(svc):
    svc.run_start({"mode": "track", "frames": 200})
    assert svc.manager.wait(WAIT)["status"] == "success"
    as_json = svc.snapshot(images=True).value()
    as_f32 = svc.snapshot(images=True, encoding="f32").value()
    for name in ("image", "edges"):
        ref = np.asarray(as_json[name])  # rounded to 6 decimals
        got = from_b64(as_f32[name])
        assert got.dtype == np.float32 and got.shape == ref.shape == (32, 32)
        np.testing.assert_allclose(got, ref, rtol=1e-6, atol=5e-7 + 1e-7 * np.abs(ref).max())
    assert {k: v for k, v in as_f32.items() if k not in ("image", "edges")} == \
        {k: v for k, v in as_json.items() if k not in ("image", "edges")}
    # one encoding per variant however many ask, and without images the encoding is moot
    before = svc.snapshot_stats()["encodes"]
    for _ in range(5):
        svc.snapshot(images=True, encoding="f32")
        svc.snapshot(images=False, encoding="f32")
    assert svc.snapshot_stats()["encodes"] == before + 1  # images=False: the plain one, made once
    with pytest.raises(RpcError) as e:
        svc.snapshot(images=True, encoding="f16")
    assert e.value.data["param"] == "encoding" and "'f16'" in str(e.value)


def test_status_gives_the_calibrations_scale_or_why_there_is_none(svc):
    cal = svc.status()["calibration"]
    assert cal["mm_per_px"] is None and "calibration.json" in cal["why"]
    assert cal["nominal_mm_per_px"] == svc.cfg.optics.mm_per_px
    # the live view's scale bar is the pictures' (io.calibration.image_scale): on the simulated
    # bench its optics, said so, not pixels (the page showed "10 px, uncalibrated")
    bench_mm = svc.cfg.bench.stage_mapping.mm_per_px
    assert cal["image_scale"] == {"mm_per_px": pytest.approx(bench_mm),
                                  "source": "the simulated bench's optics"}
    path = svc.state_dir / "calibration.json"
    save_calibration(Calibration(px_per_mm=2.5, angle_deg=0.0, offset_px=(0.0, 0.0), residual_rms_px=0.1,
                                 dark_v=0.01, dark_noise_v=1e-4, time="2026-12-18T00:00:00Z"), path)
    cal = svc.status()["calibration"]
    assert cal["mm_per_px"] == pytest.approx(0.4) and cal["why"] is None and cal["path"] == str(path)
    scale = cal["image_scale"]
    assert scale["mm_per_px"] == pytest.approx(0.4) and "calibration" in scale["source"]
    path.write_text("{not json")
    cal = svc.status()["calibration"]
    assert cal["mm_per_px"] is None and "calibration.json" in cal["why"]


@pytest.mark.slow
def test_a_daemon_with_a_view_section_serves_the_page_with_a_token_kept_across_restarts(tmp_path):
    port = free_port()
    cfg = sim_config(tmp_path, M=32, extra=f"\n[view]\nport = {port}\n")
    d = DaemonProcess(cfg)
    try:
        token_file = tmp_path / "state" / "view.token"
        token = token_file.read_text().strip()
        assert len(token) >= 32 and token_file.stat().st_mode & 0o077 == 0
        assert get(f"http://127.0.0.1:{port}/?token={token}") == 200
        assert get(f"http://127.0.0.1:{port}/") == 403
        d.stop()
        d = DaemonProcess(cfg)
        assert token_file.read_text().strip() == token
        assert get(f"http://127.0.0.1:{port}/?token={token}") == 200
    finally:
        d.stop()


@pytest.mark.slow
def test_fsitrack_view_prints_its_url_and_serves_it(tmp_path):
    cfg = sim_config(tmp_path, M=32)
    d = DaemonProcess(cfg)
    p = subprocess.Popen([*FSITRACK, "view", "--config", str(cfg), "--port", "0"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=daemon_env(cfg))
    try:
        line = p.stdout.readline()
        why = p.stderr.read() if p.poll() is not None else ""
        assert line.startswith("fsitrack view: http://127.0.0.1:"), (line, why)
        url = line.split(": ", 1)[1].strip()
        assert get(url) == 200
        assert get(url.split("?")[0]) == 403
    finally:
        p.terminate()
        p.wait(30)
        d.stop()
