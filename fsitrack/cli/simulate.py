"""``fsitrack simulate``: the paper's simulations and experiments (Fig. 2, Fig. 3, Table I, Fig. 6b)."""

from __future__ import annotations

import argparse
from pathlib import Path

from fsitrack.cli.common import EXIT_OK, print_json


def cmd_simulate(a: argparse.Namespace) -> int:
    out = Path(a.out or f"fsitrack-out/simulate-{a.what}")
    out.mkdir(parents=True, exist_ok=True)
    progress = not a.quiet
    if a.what == "locate":
        doc = _sim_locate(a, out, progress)
    elif a.what == "noise":
        doc = _sim_noise(a, out, progress)
    elif a.what == "monitor":
        doc = _sim_monitor(a, out, progress)
    else:
        doc = _sim_experiment(a, out, progress)
    if a.json:
        print_json(doc)
    return EXIT_OK


def _sim_locate(a, out: Path, progress: bool) -> dict:
    from fsitrack.experiments import figures, locate
    from fsitrack.io.results import write_json

    res = locate.run(trials=a.trials, seed=a.seed, progress=progress)
    figures.write_csv(out / "locate.csv", res["rows"])
    figures.locate_figure(out / "locate.png", res["rows"])
    doc = {k: v for k, v in res.items()}
    doc["best_k_by_size"] = {str(k): v for k, v in res["best_k_by_size"].items()}
    doc["paper"] = "1/128 best at every size; RMSE below 1 px for objects under 66x66"
    write_json(out / "summary.json", doc)
    if not a.json:
        for s, k in res["best_k_by_size"].items():
            r = next(r for r in res["rows"] if r["size_px"] == s and r["k"] == 1)
            print(f"{s:4d} px: best frequency {k}/128; RMSE at 1/128 = {r['rmse_px']:.3f} px "
                  f"(circular-linear centroid gap {r['centroid_gap_px']:.3f} px)")
        print(f"comparison: {res['comparison']}")
        print(f"why: {res['why_above_1px']}")
        print(f"noise model: {res['noise_model']}")
        print(f"pictures: {out / 'locate.png'}  table: {out / 'locate.csv'}")
    return doc


def _sim_noise(a, out: Path, progress: bool) -> dict:
    from fsitrack.experiments import figures, noise
    from fsitrack.io.results import write_json

    snrs = tuple(a.snr) if a.snr else noise.DEFAULT_SNRS
    res = noise.run(snrs=snrs, seed=a.seed, progress=progress)
    figures.write_csv(out / "noise.csv", res["rows"])
    figures.noise_figure(out / "noise.png", res)
    doc = {"rows": res["rows"], "noise_model": res["noise_model"]}
    write_json(out / "summary.json", doc)
    if not a.json:
        for r in res["rows"]:
            print(f"SNR {r['snr_db']:5.1f} dB: tracking RMSE {r['tracking_rmse_px']:.4f} px "
                  f"(smoothed {r['tracking_rmse_smoothed_px']:.4f}), PSNR {r['psnr_db']:.2f} dB, "
                  f"SSIM {r['ssim']:.3f} (Wiener {r['psnr_wiener_db']:.2f} dB, {r['ssim_wiener']:.3f})")
        print(f"noise model: {res['noise_model']}")
        print(f"pictures: {out / 'noise.png'}  table: {out / 'noise.csv'}")
    return doc


def _sim_monitor(a, out: Path, progress: bool) -> dict:
    import time

    from fsitrack.daemon.logs import configure_logging
    from fsitrack.experiments import figures
    from fsitrack.experiments import monitor as mon
    from fsitrack.io.results import write_json

    configure_logging("warning")  # the runs' own journal lines stay out of the report
    t0 = time.monotonic()
    speeds = tuple(a.speeds) if a.speeds else mon.SPEEDS_PX_S
    doc = mon.run(out, speeds=speeds, progress=progress)
    doc["run_time_s"] = round(time.monotonic() - t0, 1)
    figures.monitor_panel(out / "monitor.png", doc)
    doc.pop("_images")
    figures.write_csv(out / "monitor.csv", doc["rows"])
    write_json(out / "summary.json", doc)
    if not a.json:
        print(mon.report_text(doc))
        print(f"  {doc['run_time_s']:.0f} s; pictures: {out / 'monitor.png'}  table: {out / 'monitor.csv'}")
    return doc


def _sim_experiment(a, out: Path, progress: bool) -> dict:
    from fsitrack.experiments import experiment as ex
    from fsitrack.experiments import figures
    from fsitrack.io.results import write_json, write_results

    cfg = ex.ExperimentConfig(seed=a.seed)
    acq = ex.acquire_all(cfg, progress=progress)
    snrs = list(a.snr) if a.snr else [40.0]
    results = []
    for snr in snrs:
        doc = ex.run_seeds(cfg, a.seeds, snr, progress=progress, acq=acq)
        d = doc.pop("_detail")
        results.append(doc)
        sub = out if len(snrs) == 1 else out / f"snr-{snr:g}dB"
        sub.mkdir(parents=True, exist_ok=True)
        figures.experiment_panel(sub / "methods.png", d["truth"], d["images"], d["edges"],
                                 doc["per_seed"][-1], d["box"])
        figures.write_csv(sub / "methods.csv", [{"method": k, **v} for k, v in doc["methods"].items()])
        figures.tracking_noise_figure(sub / "tracking_noise.png", doc["raw_tracking_study"],
                                      doc["methods"]["fsi"]["psnr_db"], ex.PAPER["tracking_rmse_px"])
        pipe = d["pipe"]
        truth = {"dx_px": acq["true_dx"], "dy_px": acq["true_dy"]}
        last = doc["per_seed"][-1]
        scores = last["methods"]["ours_wiener"]
        write_results(sub / "ours", pipe.image(), pipe.edges(), pipe.trajectory(), acq["t_frame"],
                      {"run_id": f"simulated experiment 1, seed {doc['seeds'][-1]}, {snr:g} dB",
                       "snr_db": snr, "seed": doc["seeds"][-1], "tracking": True,
                       "tracking_rmse_px": last["tracking_rmse_px"],
                       "tracking_rmse_smoothed_px": last["tracking_rmse_smoothed_px"],
                       "image_origin_px": list(pipe.recon.window_origin(pipe.origin)),
                       "image_scale": ex.PAPER_SCALE,
                       "quality": {"psnr_db": scores["psnr_db"], "ssim": scores["ssim"]}},
                      truth=truth, truth_image=d["truth"])
        write_json(sub / "summary.json", doc)
        if not a.json:
            print(ex.report_text(doc))
            print(f"  pictures: {sub / 'methods.png'}, {sub / 'ours'}/(image|edges|trajectory).png")
    return results[0] if len(results) == 1 else {"sweep": results}


def add_parsers(sub) -> None:
    sp = sub.add_parser("simulate", help="reproduce the paper's simulations and experiment")
    sp.add_argument("what", choices=("locate", "noise", "experiment", "monitor"))
    sp.add_argument("--out", type=Path, default=None)
    sp.add_argument("--json", action="store_true")
    sp.add_argument("--snr", type=float, nargs="+", default=None, help="SNR(s) in dB")
    sp.add_argument("--seed", type=int, default=0)
    sp.add_argument("--seeds", type=int, default=1,
                    help="experiment: noise seeds --seed .. --seed+K-1; medians and per-seed figures")
    sp.add_argument("--trials", type=int, default=10, help="locate: trials per size")
    sp.add_argument("--speeds", type=float, nargs="+", default=None,
                    help="monitor: object speeds in px/s (default 276 460 644, the paper's)")
    sp.add_argument("--quiet", action="store_true", help="no progress bars")
    sp.set_defaults(func=cmd_simulate)
