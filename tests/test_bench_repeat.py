"""Repeated measurements: interleaved rounds, spreads, paired speed-ups and the busy flag, on
fakes with known answers (and one real busy machine: processes that burn every core)."""

from __future__ import annotations

import multiprocessing
import os
import time

import pytest

from nerf.bench import repeat
from nerf.bench.micro import time_call
from nerf.bench.repeat import (
    MIN_REPETITIONS,
    flag_busy,
    noise_probe,
    paired_ratios,
    run_schedule,
    schedule,
    spread,
)
from nerf.bench.report import markdown
from nerf.bench.rounds import summarise


def test_spread_is_median_and_range():
    assert spread([3.0, 1.0, 2.0, 10.0, 4.0]) == {"median": 3.0, "min": 1.0, "max": 10.0, "n": 5}
    assert spread([1.0, 2.0, 3.0, 4.0])["median"] == 2.5
    with pytest.raises(ValueError, match="no samples"):
        spread([])


def test_every_round_runs_every_config_once_in_its_own_order():
    names = ["a", "b", "c", "d", "e", "f"]
    jobs = schedule(names, 5, seed=1)
    assert len(jobs) == 5 * len(names)
    orders = [[n for r, n in jobs if r == round_] for round_ in range(5)]
    assert all(sorted(order) == names for order in orders)
    assert [r for r, _ in jobs] == sorted(r for r, _ in jobs)  # rounds run one after another
    assert len({tuple(order) for order in orders}) > 1  # shuffled per round, not once
    assert schedule(names, 5, seed=1) == jobs and schedule(names, 5, seed=2) != jobs
    with pytest.raises(ValueError, match="repeat"):
        schedule(["a", "a"], 5)
    with pytest.raises(ValueError, match="repetitions"):
        schedule(names, 0)


def test_speedups_are_ranges_of_ratios_within_each_round():
    baseline = {0: 2.0, 1: 4.0, 2: 6.0, 3: 100.0}  # round 3 has no partner
    config = {0: 1.0, 1: 1.0, 2: 2.0}
    assert paired_ratios(baseline, config) == {"median": 3.0, "min": 2.0, "max": 4.0, "n": 3}
    assert paired_ratios({0: 1.0}, {1: 1.0}) is None


def test_time_call_times_at_least_five_blocks_after_warming_up():
    calls = []
    t = time_call(lambda: (calls.append(1), time.sleep(0.002)), min_run_time=1e-3)
    assert t["runs"] >= MIN_REPETITIONS and len(calls) > t["runs"]  # the warm-up is extra
    assert 0.002 <= t["min"] <= t["median"] <= t["max"]


def _probe(others=0.0, reference=1.0):
    return {"load_average": [0.0] * 3, "runnable_others": others, "reference_seconds": reference}


def test_busy_flag_fires_on_load_or_a_slow_reference_and_not_when_quiet():
    assert flag_busy([_probe(0.3, 1.0), _probe(0.9, 1.1)], cores=2, best_reference=1.0) == []
    loaded = flag_busy([_probe(1.7, 1.0), _probe()], cores=2, best_reference=1.0)
    assert len(loaded) == 1 and "1.7 other threads runnable (> 1.5)" in loaded[0]
    slow = flag_busy([_probe(), _probe(0.0, 1.2)], cores=2, best_reference=1.0)
    assert len(slow) == 1 and "20 % slower" in slow[0]
    assert flag_busy([_probe(0.0, 1.2)], cores=2, best_reference=1.0, slowdown=0.25) == []


def test_run_schedule_probes_around_every_job_and_flags_the_slow_stretch(monkeypatch):
    """The reference slows down while one job runs: that job's 'after' probe and the next
    one's 'before' probe see it; every other job stays quiet."""
    monkeypatch.setattr(repeat, "_runnable_others", lambda samples, interval: 0.0)
    state = {"slow": False}

    def reference():
        time.sleep(0.06 if state["slow"] else 0.02)

    def measure(name):
        state["slow"] = name == "b" and not state.get("done")
        state["done"] = state.get("done") or name == "b"
        return {"value": name}

    jobs = schedule(["a", "b", "c"], 2, seed=0)
    seen = []
    records = run_schedule(jobs, measure, reference, cores=2, on_record=seen.append)
    assert [(r["round"], r["name"]) for r in records] == jobs and seen == records
    assert all(r["result"] == {"value": r["name"]} and len(r["probes"]) == 2 for r in records)
    first_b = next(i for i, r in enumerate(records) if r["name"] == "b")
    flagged = {i for i, r in enumerate(records) if r["busy"]}
    assert first_b in flagged and flagged <= {first_b, first_b + 1}


def _burn(seconds):
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


@pytest.mark.skipif(not os.path.exists("/proc/loadavg"), reason="no /proc/loadavg")
def test_a_machine_with_every_core_busy_is_flagged():
    cores = os.cpu_count() or 1
    context = multiprocessing.get_context("fork")
    burners = [context.Process(target=_burn, args=(3.0,)) for _ in range(cores)]
    for p in burners:
        p.start()
    try:
        time.sleep(0.3)
        probe = noise_probe(None)
    finally:
        for p in burners:
            p.terminate()
            p.join()
    assert probe["runnable_others"] >= cores - 0.5
    assert flag_busy([probe], cores, None)


def test_runnable_others_reads_the_fourth_field_less_the_reader(tmp_path):
    fake = tmp_path / "loadavg"
    fake.write_text("2.50 1.90 1.40 4/612 12345\n")
    assert repeat._runnable_others(3, 0.0, str(fake)) == 3.0
    assert repeat._runnable_others(3, 0.0, str(tmp_path / "missing")) is None


def _record(round_, name, result, busy=()):
    return {"round": round_, "name": name, "result": result, "probes": [], "busy": list(busy)}


def _fake_records():
    """Five rounds of ceilings and two passes of a tiny network with known times."""
    ceiling = {
        "cores": 2,
        "fma_core": {"unit": "avx2", "lanes": 8, "threads": 1, "samples": [50.0, 50.0]},
        "fma_all": {"unit": "avx2", "lanes": 8, "threads": 2, "samples": [90.0, 110.0]},
        "amx": {"unit": "amx", "unavailable": "not available on this CPU"},
        "bandwidth": {"n_bytes": 3 << 28, "threads": 2, "samples": [18.0, 22.0]},
    }
    for key in ("fma_core", "fma_all", "bandwidth"):
        ceiling[key].update(spread(ceiling[key]["samples"]))
    products = [[1000, 100, 100]]  # 2e7 FLOPs

    def field(seconds, bf16, kernel):
        return {
            "name": "mlp",
            "bf16": bf16,
            "kernel": kernel,
            "n_points": 1000,
            "seconds": {"median": seconds, "min": seconds, "max": seconds},
            "products": products,
        }

    records = []
    for r, base in enumerate([1.0, 2.0, 3.0, 4.0, 5.0]):
        records.append(_record(r, "ceilings", ceiling))
        records.append(_record(r, "mlp | fp32 | module", field(base * 1e-3, False, "module")))
        busy = ["reference 40 % slower"] if r == 4 else []
        records.append(_record(r, "mlp | bf16 | amx", field(0.5e-3, True, "amx"), busy))
    return records


def test_summary_takes_medians_over_rounds_and_pairs_the_speedups():
    summary = summarise(_fake_records(), native=False)
    fields = {row["config"]: row for row in summary["fields"]}
    base, fast = fields["mlp | fp32 | module"], fields["mlp | bf16 | amx"]
    assert base["seconds"] == {"median": 3e-3, "min": 1e-3, "max": 5e-3, "n": 5}
    assert fast["speedup"] == {"median": 6.0, "min": 2.0, "max": 10.0, "n": 5}
    assert "speedup" not in base and fast["busy_rounds"] == 1 and base["busy_rounds"] == 0
    # 2e7 FLOPs in 3 ms: 6.67 GFLOP/s against the FMA peak (median 100, compute-bound).
    assert base["bound"] == "compute" and base["fraction"]["median"] == pytest.approx(2 / 30)
    # bf16 without native support: held against the fp32 FMA peak, said so.
    assert "emulated" in fast["ceiling_unit"]
    assert summary["ceilings"]["fma_all"]["median"] == 100.0
    assert summary["ceilings"]["fma_all"]["n"] == 10


def test_report_marks_busy_rows_and_names_no_library_roofline():
    summary = summarise(_fake_records(), native=False)
    records = [{k: v for k, v in r.items() if k != "result"} for r in _fake_records()]
    report = {
        "machine": {"cpu": "x", "cores": 2, "isa": ["avx2"], "torch": "t", "threads": 2},
        "runs": [],
        "records": records,
        **summary,
    }
    report["machine"]["load_average"] = [0.0, 0.0, 0.0]
    text = markdown(report)
    assert "busy 1/5" in text and "reference 40 % slower" in text
    assert "not available on this CPU" in text
    assert "bf16 roofline" not in text
