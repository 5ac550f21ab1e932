"""The benchmark's report arithmetic (bench/run.py): which settings it compares and how."""
import importlib.util
from pathlib import Path

import pytest

RUN = Path(__file__).resolve().parents[1] / "bench" / "run.py"


@pytest.fixture(scope="module")
def run():
    spec = importlib.util.spec_from_file_location("bench_run", RUN)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def rec(method, rays, e, local, scene="s", status="ok", noise=None, allocation=None,
        repeat=None):
    return {"scene": scene, "renderer": "radiosity", "method": method, "rays": rays,
            "rrmse_4x4": e, "seconds_local": local,
            "seconds_total": None if local is None else local + 10.0,
            "status": status, "noise_4x4": noise, "allocation": allocation,
            "seconds_local_repeat": repeat}


def test_f_against_c_takes_the_fastest_E_or_F_at_no_higher_error(run):
    records = [rec("C", 1, 0.020, 30.0), rec("C", 4, 0.017, 90.0),
               rec("F", 16, 0.021, 3.0),            # faster but less accurate than C1
               rec("F", 64, 0.019, 9.0),            # <= C1's error, slower than E64
               rec("E", 64, 0.0195, 8.0),           # also <= C1's error, and faster: the match
               rec("B", None, 0.010, 1.0),          # not E or F: never the match
               rec("F", 128, 0.016, 20.0, status="timeout"),   # not ok: ignored
               rec("C", 16, None, None, status="skipped: predicted")]
    rows = run.f_against_c({"records": records})
    assert [r["c_rays"] for r in rows] == [1, 4]
    m = rows[0]["match"]
    assert (m["method"], m["rays"]) == ("E", 64)
    assert m["ratio_local"] == pytest.approx(30.0 / 8.0)
    assert m["ratio_total"] == pytest.approx(40.0 / 18.0)
    # nothing reaches C4's 1.7 %: no match, and the closest error is reported
    assert rows[1]["match"] is None and rows[1]["closest"] == pytest.approx(0.019)


def test_the_local_plan_runs_the_cheapest_C_before_D_and_the_rest_of_C_last(run):
    plan = run.local_plan("ABCDEF", (4, 16, 64))
    assert plan == [("A", None), ("B", None), ("F", 4), ("E", 4), ("F", 16), ("E", 16),
                    ("F", 64), ("E", 64), ("C", 1), ("F", 32), ("F", 48),
                    ("F", 8, "uncertainty"), ("F", 16, "uncertainty"),
                    ("F", 24, "uncertainty"), ("F", 32, "uncertainty"),
                    ("F", 48, "uncertainty"), ("F", 56, "uncertainty"),
                    ("F", 64, "uncertainty"), ("F", 72, "uncertainty"),
                    ("F", 80, "uncertainty"), ("F", 96, "uncertainty"), ("D", 4), ("D", 16),
                    ("D", 64), ("C", 4), ("C", 16), ("C", 64)]
    # F's in-between budgets only where C runs to compare with, and not twice
    assert run.local_plan("ABCF", (4, 32)) == [("A", None), ("B", None), ("F", 4), ("F", 32),
                                               ("C", 1), ("F", 48), ("F", 8, "uncertainty"),
                                               ("F", 16, "uncertainty"),
                                               ("F", 24, "uncertainty"), ("F", 32, "uncertainty"),
                                               ("F", 48, "uncertainty"),
                                               ("F", 56, "uncertainty"),
                                               ("F", 64, "uncertainty"),
                                               ("F", 72, "uncertainty"), ("F", 80, "uncertainty"),
                                               ("F", 96, "uncertainty"), ("C", 4), ("C", 32)]
    assert run.local_plan("AEF", (4, 16)) == [("A", None), ("F", 4), ("E", 4), ("F", 16),
                                              ("E", 16)]


def test_f_against_c_at_equal_noise_uses_only_measured_noise(run):
    records = [rec("C", 1, 0.020, 30.0, noise=0.0030), rec("C", 4, 0.019, 90.0),
               rec("F", 16, 0.021, 3.0, noise=0.0040),                 # noisier than C1
               rec("F", 32, 0.0201, 5.0, noise=0.0029),                # quiet enough, slower
               rec("F", 16, 0.0202, 4.0, noise=0.0028, allocation="uncertainty"),  # the match
               rec("F", 8, 0.0205, 2.0)]                               # noise not measured
    rows = run.f_against_c({"records": records})
    n = rows[0]["match_noise"]
    assert (n["method"], n["rays"], n["allocation"]) == ("F", 16, "uncertainty")
    assert n["ratio_local"] == pytest.approx(30.0 / 4.0)
    assert run._setting(n) == "F16u"
    # at equal error no F reaches C1's 2.0 %
    assert rows[0]["match"] is None and rows[0]["closest"] == pytest.approx(0.0201)
    # C4's noise was not measured: no comparison at equal noise
    assert rows[1]["match_noise"] is None and rows[1]["c_noise_4x4"] is None


def test_noise_4x4_is_the_block_rms_of_the_difference(run, shared_dir):
    # (shared_dir: the 4x4 blocks are ../shared/tools/score.py's)
    import numpy as np
    rng = np.random.default_rng(0)
    ref = np.full((64, 64, 3), 2.0)
    a = ref + rng.normal(0, 0.1, ref.shape)
    b = ref + rng.normal(0, 0.1, ref.shape)
    # independent pixel noise of sd 0.1: 4x4 means have sd 0.1 / 4, over the mean 2
    assert run.noise_4x4(a, b, ref) == pytest.approx(0.1 / 4 / 2.0, rel=0.1)
    assert run.noise_4x4(a, a, ref) == 0.0


def test_f_against_c_at_equal_noise_times_each_side_by_its_faster_render(run):
    records = [rec("C", 1, 0.020, 30.0, noise=0.0030, repeat=27.0),
               rec("F", 16, 0.0202, 4.0, noise=0.0028, repeat=5.0),   # 4.0 s is its faster
               rec("F", 32, 0.0201, 4.5, noise=0.0029, repeat=3.6),   # 3.6 s: the match
               rec("F", 48, 0.0199, 6.0, noise=0.0035, repeat=2.0)]   # noisier than C1
    rows = run.f_against_c({"records": records})
    n = rows[0]["match_noise"]
    assert (n["rays"], n["seconds_local"], n["c_seconds_local"]) == (32, 3.6, 27.0)
    assert n["ratio_local"] == pytest.approx(27.0 / 3.6)
    assert n["ratio_total"] == pytest.approx((10.0 + 27.0) / (10.0 + 3.6))
    # at equal rrmse_4x4 the first render of each, as before
    m = rows[0]["match"]
    assert (m["rays"], m["seconds_local"], m["ratio_local"]) == (48, 6.0, pytest.approx(5.0))
    assert run.fastest_local(rec("F", 8, 0.02, 2.0)) == 2.0           # rendered once


def test_head_to_head_picks_C1_and_the_fewest_rays_at_its_noise(run):
    ls = object()
    noise_runs = {("C", 1, None): (0.0014, 7.0, ls),
                  ("F", 32, None): (0.0030, 2.0, ls), ("F", 48, None): (0.0013, 2.5, ls),
                  ("F", 48, "uncertainty"): (0.0016, 2.2, ls),
                  ("F", 72, "uncertainty"): (0.0012, 2.6, ls),
                  ("F", 96, "uncertainty"): (0.0011, 3.0, ls)}
    assert run.head_to_head_picks(noise_runs) == [("C", 1, None), ("F", 48, None),
                                                  ("F", 72, "uncertainty")]
    assert run.head_to_head_picks({k: v for k, v in noise_runs.items() if k[0] != "C"}) == []
    # nothing as quiet as C1: no head-to-head
    assert run.head_to_head_picks({("C", 1, None): (0.001, 7.0, ls),
                                   ("F", 32, None): (0.003, 2.0, ls)}) == []


def test_f_against_c_at_equal_noise_uses_the_head_to_head_times(run):
    records = [rec("C", 1, 0.020, 9.0, noise=0.0014, repeat=8.0),
               rec("F", 72, 0.020, 2.0, noise=0.0012, allocation="uncertainty", repeat=2.9),
               rec("F", 96, 0.020, 2.4, noise=0.0011, allocation="uncertainty", repeat=2.5)]
    h2h = {"scene": "s", "status": "ok", "entries": [
        {"method": "C", "rays": 1, "allocation": "contribution", "seconds": [7.0, 7.5, 7.2]},
        {"method": "F", "rays": 72, "allocation": "uncertainty", "seconds": [2.6, 2.4, 2.5]}]}
    # without it: each side's faster of its two renders, the fastest quiet F
    m = run.f_against_c({"records": records})[0]["match_noise"]
    assert (m["rays"], m["seconds_local"], m["c_seconds_local"]) == (72, 2.0, 8.0)
    # with it: the fastest of all renders of each side in it (F96 took no part)
    m = run.f_against_c({"records": records, "head_to_head": [h2h]})[0]["match_noise"]
    assert (m["rays"], m["seconds_local"], m["c_seconds_local"]) == (72, 2.0, 7.0)
    assert m["ratio_local"] == pytest.approx(3.5) and m["head_to_head_rounds"] == 3
    # a skipped one, or one for another scene, changes nothing
    for other in ({**h2h, "status": "skipped: predicted 90 s"}, {**h2h, "scene": "t"}):
        m = run.f_against_c({"records": records, "head_to_head": [other]})[0]["match_noise"]
        assert m["c_seconds_local"] == 8.0 and "head_to_head_rounds" not in m


def cycles(spp, secs, e, scene="s"):
    return {"scene": scene, "renderer": "cycles", "method": None, "rays": None, "spp": spp,
            "rrmse_4x4": e, "seconds_total": secs, "status": "ok"}


def test_readme_table_takes_the_most_accurate_setting_and_cycles_time_at_its_error(run):
    records = [cycles(64, 10.0, 0.04), cycles(256, 40.0, 0.02),
               rec("F", 16, 0.030, 2.0), rec("F", 32, 0.025, 3.0, allocation="uncertainty"),
               rec("C", 4, 0.020, None, status="skipped: predicted 90 s")]
    result = {"records": records, "machine": {"cpu": "CPU", "cpu_count": 2, "bpy": "4.5"},
              "source": {"commit": "0123456789abcdef"}}
    result["speedup"] = run.speedups(result)
    md = run.readme_results(result)
    # F32u (2.5 %, 13 s) is the most accurate that ran; Cycles reaches 2.5 % in 40 (2/2.5)^2 s
    assert "| s | F32u | 2.50 % | 13.0 | 25.6 |" in md
    # the README names no commit (history lives in git); bench/README.md's report does
    assert "0123456789ab" not in md and "bench/README.md" in md


def test_generated_sections_are_found_only_on_lines_of_their_own(run, tmp_path):
    f = tmp_path / "R.md"
    f.write_text("Prose quotes `<!-- a -->` and `<!-- b -->`.\n\n<!-- a -->\nold\n<!-- b -->\nend\n")
    run.replace_sections({f: [("<!-- a -->", "<!-- b -->", "new\ntable")]})
    assert f.read_text() == ("Prose quotes `<!-- a -->` and `<!-- b -->`.\n\n<!-- a -->\nnew\n"
                             "table\n<!-- b -->\nend\n")
    g = tmp_path / "G.md"
    g.write_text("no markers\n")
    with pytest.raises(SystemExit):                     # checked before anything is written
        run.replace_sections({f: [("<!-- a -->", "<!-- b -->", "x")],
                              g: [("<!-- a -->", "<!-- b -->", "x")]})
    assert "new\ntable" in f.read_text()


def test_reports_from_an_old_result_without_pictures_or_audit(run, tmp_path, monkeypatch):
    readme, bench = tmp_path / "README.md", tmp_path / "bench" / "README.md"
    bench.parent.mkdir()
    readme.write_text("# R\n<!-- picture:start -->\n<!-- picture:end -->\n"
                      "<!-- results:start -->\n<!-- results:end -->\n")
    bench.write_text("## Latest results\n<!-- bench:start -->\n<!-- bench:end -->\n")
    monkeypatch.setattr(run, "README", readme)
    monkeypatch.setattr(run, "BENCH_README", bench)
    records = [run.record("s", "cycles", spp=256, seconds_total=40.0, rrmse=0.04,
                          rrmse_4x4=0.02, p99=0.5),
               run.record("s", "radiosity", method="F", rays=16, spp=4, seconds_global=10.0,
                          seconds_local=2.0, seconds_total=12.0, shadow_rays_per_pixel=14.0,
                          rrmse=0.06, rrmse_4x4=0.03, p99=0.5, allocation="contribution")]
    result = {"records": records, "machine": {}, "date": "2026-01-01T00:00:00+00:00",
              "wall_seconds": 60.0, "budget_seconds": 600.0, "command": "python bench/run.py",
              "global_pass": [{"scene": "s", "status": "ok"}], "scaling": []}
    result["speedup"] = run.speedups(result)
    out = tmp_path / "results"
    out.mkdir()
    run.write_reports(result, out, update_readme=True)
    text = readme.read_text()
    assert "| s | F16 | 3.00 % |" in text and "made by `make bench`" in text
    assert "Speed-up at equal error" in bench.read_text()
    assert (out / "latest.md").exists()
