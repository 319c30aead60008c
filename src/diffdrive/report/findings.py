"""What a results folder found, in a few sentences, each read from the results' JSON when the
report is written: the number, the source's claim it is held against, pass or fail.

A study marks its summary.json with ``"study": NAME``; each known study has a rule here. A
folder with no rule of its own (one run, a Monte Carlo batch, a comparison) gets the generic
findings of its kind when it is the report's top folder. Nothing is cached: change a number in
a summary.json and the finding changes with it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from diffdrive.report.blocks import ReportInputError, read_json
from diffdrive.report.fmt import (
    OPEN_SIDES,
    few_pairs,
    fmt_number,
    fmt_p,
    fmt_quantity,
    quantity,
)

MAX_FINDINGS = 8
SOURCE = "Xu, Yang & Gadsden 2020"


@dataclass
class Finding:
    text: str                 # the sentence
    value: str                # our figure, as it reads
    claim: str | None         # the source's claim it is held against; None: no claim
    passed: bool | None       # None when there is no claim to meet
    source: str               # the results file it was read from, relative to the report
    figure: str | None = None  # a figure that shows it, relative to the report
    figure_caption: str = ""


def _num(x: Any) -> float:
    if isinstance(x, bool) or not isinstance(x, int | float):
        raise ReportInputError(f"expected a number, found {x!r}")
    return float(x)


def _get(d: Any, *keys: str) -> Any:
    for k in keys:
        if not isinstance(d, Mapping) or k not in d:
            raise ReportInputError(f"no {'/'.join(keys)}")
        d = d[k]
    return d


def _nees_claim(lo: float, hi: float) -> str:
    return f"a consistent filter: NEES inside [{fmt_number(lo)}, {fmt_number(hi)}]"


def _speed_jump(rel: Path, s: Mapping[str, Any]) -> Iterator[Finding]:
    bio = [_num(x) for x in _get(s, "laws", "bioinspired", "max_abs_v_cmd")]
    conv = [_num(x) for x in _get(s, "laws", "backstepping", "max_abs_v_cmd")]
    errors = [_num(x) for x in _get(s, "initial_error_m")]
    bound = _num(_get(s, "bound_B_plus_v_d"))
    yield Finding(
        text=(f"Over initial errors from {fmt_number(min(errors))} to "
              f"{fmt_number(max(errors))} m, the bioinspired law's peak commanded speed stays at "
              f"{fmt_quantity(max(bio), 'm/s')} or less, while the conventional law's grows with "
              f"the error, to {fmt_quantity(max(conv), 'm/s')}."),
        value=f"peak {fmt_quantity(max(bio), 'm/s')}",
        claim=f"{SOURCE}: no speed jump, peak ≤ B + v_d = {fmt_quantity(bound, 'm/s')}",
        passed=max(bio) <= bound, source=str(rel / "summary.json"),
        figure=str(rel / "figures" / "peak_v_cmd.png"),
        figure_caption="Speed jump: peak commanded speed against the initial error")


def _paper(rel: Path, s: Mapping[str, Any]) -> Iterator[Finding]:
    scenarios = _get(s, "scenarios")
    spec, sc = next(iter(scenarios.items()))  # the straight line comes first
    variants = _get(sc, "variants")
    bound = _num(_get(sc, "bound_B_plus_v_d"))

    def pick(law: str) -> tuple[str, Mapping[str, Any]]:
        for label, v in variants.items():
            if v.get("law") == law and v.get("estimated"):
                return label, v
        raise ReportInputError(f"no {law} variant with estimation in {spec}")

    (_, bio), (_, conv) = pick("bioinspired"), pick("backstepping")
    runs = int(_num(bio["runs"]))
    m_bio, m_conv = _get(bio, "metrics"), _get(conv, "metrics")
    v_bio, v_conv = _num(m_bio["max_abs_v_cmd"]["mean"]), _num(m_conv["max_abs_v_cmd"]["mean"])
    v_max = _num(m_bio["max_abs_v_cmd"]["max"])
    where = str(sc.get("label", spec))
    sub = rel / str(sc.get("folder", spec))
    yield Finding(
        text=(f"{where}, with KF+UKF feedback: the bioinspired law's peak commanded speed is "
              f"{fmt_quantity(v_bio, 'm/s')} against {fmt_quantity(v_conv, 'm/s')} for "
              f"backstepping (means of {runs} runs)."),
        value=f"{fmt_quantity(v_bio, 'm/s')}, at most {fmt_quantity(v_max, 'm/s')} in {runs} runs",
        claim=f"{SOURCE}: lower than backstepping and ≤ B + v_d = {fmt_quantity(bound, 'm/s')}",
        passed=v_max <= bound and v_bio < v_conv, source=str(rel / "summary.json"),
        figure=str(sub / "figures" / "v_cmd.png"),
        figure_caption=f"{where}: commanded speed of run 0, every variant")
    r_bio = _num(m_bio["rmse_position_error_m"]["mean"])
    r_conv = _num(m_conv["rmse_position_error_m"]["mean"])
    yield Finding(
        text=(f"The price is a gentler approach: the bioinspired law's RMS position error is "
              f"{fmt_quantity(r_bio, 'm')} against {fmt_quantity(r_conv, 'm')} for backstepping; "
              f"both end within {fmt_quantity(max(_num(m_bio['final_position_error_m']['mean']), _num(m_conv['final_position_error_m']['mean'])), 'm')} of the reference."),  # noqa: E501
        value=f"{fmt_quantity(r_bio, 'm')} vs {fmt_quantity(r_conv, 'm')}", claim=None,
        passed=None, source=str(rel / "summary.json"),
        figure=str(sub / "figures" / "error_envelopes.png"))


def _pset(rel: Path, s: Mapping[str, Any]) -> Iterator[Finding]:
    h = _get(s, "headline")
    worst = _num(h["ukf_max_position_error_after_1s_m"])
    claim = _num(h.get("claim_m", 0.020))
    after = _num(h.get("after_s", 1.0))
    trials = _get(s, "trials")
    runs = int(_num(s["runs"]))
    yield Finding(
        text=(f"The problem set's range-finder UKF keeps the position error under "
              f"{fmt_quantity(worst, 'm')} from t = {fmt_number(after)} s on, in every run "
              f"({len(trials)} noise trials × {runs} runs)."),
        value=f"worst {fmt_quantity(worst, 'm')}",
        claim=f"the problem set's write-up: under {fmt_quantity(claim, 'm')}",
        passed=worst < claim, source=str(rel / "summary.json"),
        figure=str(rel / "figures" / "paths_trial5.png"),
        figure_caption="Problem set, trial 5: true paths and UKF estimates in the arena")
    last = max(trials, key=lambda k: int(k) if str(k).isdigit() else 0)
    pose = _get(trials[last], "ukf", "pose")
    nees = _num(pose["nees_mean"])
    lo, hi = (_num(x) for x in pose["nees_bounds_95"])
    yield Finding(
        text=(f"Its NEES in trial {last}, the one whose noise the filter models, is "
              f"{fmt_number(nees)}, inside its 95 % χ² band [{fmt_number(lo)}, {fmt_number(hi)}] "
              f"(3 dof, {runs} runs): the filter's covariance is honest."
              if lo <= nees <= hi else
              f"Its NEES in trial {last}, the one whose noise the filter models, is "
              f"{fmt_number(nees)}, outside its 95 % χ² band [{fmt_number(lo)}, "
              f"{fmt_number(hi)}] (3 dof, {runs} runs)."),
        value=f"NEES {fmt_number(nees)}",
        claim=_nees_claim(lo, hi),
        passed=lo <= nees <= hi, source=str(rel / "summary.json"),
        figure=str(rel / "figures" / "nees.png"))


def _compare(rel: Path, s: Mapping[str, Any]) -> Iterator[Finding]:
    paired = s.get("paired")
    if not isinstance(paired, Mapping):
        return
    base = paired.get("baseline", "the baseline")
    shown = 0
    for r in paired.get("rows", []):
        if r.get("metric") not in ("rmse_position_error_m", "max_abs_v_cmd",
                                   "final_position_error_m") or shown >= 6:
            continue
        q = quantity(r["metric"])
        d = r.get("mean_diff")
        if d is None:
            continue
        lo, hi = r["ci95"]
        ci = f"95 % CI {fmt_quantity(lo, q.unit)} to {fmt_quantity(hi, q.unit)}"
        runs = (f"lower in {r['wins']} of {r['n']} paired runs, p {fmt_p(r['p_value'])} "
                "(Wilcoxon)")
        if few_pairs(r):  # the rest have no value: say on how few it rests
            runs += (f"; on {r['n']} of {r['n'] + r.get('n_dropped', 0)} pairs only, the "
                     "others have no value")
        if lo is not None and hi is not None and lo < 0 < hi:
            what = (f"no clear difference in {q.label}: {'+' if d > 0 else '−'}"
                    f"{fmt_quantity(abs(d), q.unit)} on average ({ci}), {runs}.")
        else:
            word = "lower" if d < 0 else "higher"
            what = f"{q.label} {word} by {fmt_quantity(abs(d), q.unit)} ({ci}), {runs}."
        yield Finding(
            text=f"{r['variant']} against {base}: {what}",
            value=f"{'−' if d < 0 else '+'}{fmt_quantity(abs(d), q.unit)}", claim=None,
            passed=None, source=str(rel / "summary.json"),
            figure=str(rel / "figures" / "error_envelopes.png"))
        shown += 1


def _montecarlo(rel: Path, s: Mapping[str, Any]) -> Iterator[Finding]:
    runs = int(_num(s["runs"]))
    m = _get(s, "metrics", "final_position_error_m")
    yield Finding(
        text=(f"{runs} runs, {int(_num(s.get('failed', 0)))} failed: final position error "
              f"{fmt_quantity(m['mean'], 'm')} on average, {fmt_quantity(m['p95'], 'm')} at "
              f"p95 (of {runs} runs)."),
        value=f"{fmt_quantity(m['p95'], 'm')} p95", claim=None, passed=None,
        source=str(rel / "summary.json"), figure=str(rel / "figures" / "error_envelope.png"))
    c = s.get("consistency")
    if isinstance(c, Mapping):
        n = c["nees"]
        lo, hi = n["band_95"]
        mean = _num(n["mean"])
        yield Finding(
            text=(f"Mean NEES {fmt_number(mean)} against its 95 % band [{fmt_number(lo)}, "
                  f"{fmt_number(hi)}] ({n['dof']} dof, {runs} runs); "
                  f"{fmt_number(100 * _num(n['steps_inside']))} % of steps inside."),
            value=f"NEES {fmt_number(mean)}",
            claim=_nees_claim(lo, hi),
            passed=lo <= mean <= hi, source=str(rel / "summary.json"),
            figure=str(rel / "figures" / "consistency.png"))


def _run(rel: Path, m: Mapping[str, Any]) -> Iterator[Finding]:
    parts = [f"status {m.get('status', '?')}"]
    for k in ("final_position_error_m", "rmse_position_error_m", "max_abs_v_cmd",
              "rmse_estimation_position_m"):
        if k in m:
            q = quantity(k)
            parts.append(f"{q.label} {fmt_quantity(m[k], q.unit)}")
    yield Finding(text="One run: " + ", ".join(parts) + ".",
                  value=fmt_quantity(m.get("final_position_error_m"), "m"), claim=None,
                  passed=None, source=str(rel / "metrics.json"),
                  figure=str(rel / "figures" / "path.png"))


def _consistency(rel: Path, e: Mapping[str, Any], name: str, what: str) -> Iterator[Finding]:
    """A log's filter: its mean NEES (with truth) and each sensor's mean NIS against their
    95 % bands."""
    src = str(rel / name)
    if e.get("nees_mean_filter") is not None:
        lo, hi = e["nees_band_95"]
        m = _num(e["nees_mean_filter"])
        yield Finding(
            text=(f"{what}: mean NEES {fmt_number(m)} over {int(_num(e['steps']))} steps against "
                  f"its 95 % band [{fmt_number(lo)}, {fmt_number(hi)}]; position RMSE "
                  f"{fmt_quantity(e['rmse_position_filter_m'], 'm')} filtered, "
                  f"{fmt_quantity(e['rmse_position_smoother_m'], 'm')} smoothed."),
            value=f"NEES {fmt_number(m)}",
            claim=_nees_claim(lo, hi),
            passed=lo <= m <= hi, source=src, figure=str(rel / "path.png"),
            figure_caption="the path, filtered and smoothed, with 2σ ellipses")
    for kind, n in (e.get("nis") or {}).items():
        if n.get("mean") is None:
            continue
        lo, hi = n["band_95"]
        m = _num(n["mean"])
        yield Finding(
            text=(f"{what}: {kind} NIS {fmt_number(m)} over {int(_num(n['updates']))} updates "
                  f"against its 95 % band [{fmt_number(lo)}, {fmt_number(hi)}]."),
            value=f"NIS {fmt_number(m)}",
            claim=f"innovations as the model expects: inside [{fmt_number(lo)}, {fmt_number(hi)}]",
            passed=lo <= m <= hi, source=src, figure=str(rel / "innovations.png"),
            figure_caption="the innovations with their ±2σ bands")


def _estimate(rel: Path, s: Mapping[str, Any]) -> Iterator[Finding]:
    yield from _consistency(rel, s, "summary.json", f"The filter on {s.get('log', 'the log')}")


def _fit(rel: Path, s: Mapping[str, Any]) -> Iterator[Finding]:
    opened = dict(zip(s["params"], s.get("interval_open") or [""] * len(s["params"]),
                      strict=True))
    written = s.get("fitted_toml_values", {})
    for name, v in s["params"].items():
        o = opened.get(name, "")
        side = OPEN_SIDES.get(o, "")
        tail = (f" Not bounded {side} by these logs: fitted.toml takes "
                f"{fmt_number(written.get(name, v['ci95_high']))}, not the estimate.") if o else ""
        yield Finding(
            text=(f"{name} = {fmt_number(v['value'])} (95 % CI {fmt_number(v['ci95_low'])} … "
                  f"{fmt_number(v['ci95_high'])}), from {fmt_number(v['start'])}.{tail}"),
            value=fmt_number(v["value"]), claim=None, passed=False if o else None,
            source=str(rel / "summary.json"),
            figure=str(rel / "likelihood_surface.png"),
            figure_caption="the innovation log-likelihood over two fitted parameters")
    if s.get("after"):
        yield from _consistency(rel, s["after"][0], "fitted_estimate.json",
                                "The fitted filter on the first log")


def _mrclam(rel: Path, s: Mapping[str, Any]) -> Iterator[Finding]:
    bars = _get(s, "bars")
    share, nees_max = _num(bars["rmse_share_of_better_peer"]), _num(bars["nees_max"])
    smooth = _num(bars["smoother_share_of_filter"])
    for r in _get(s, "robots"):
        rmse, best = _num(r["rmse_position_filter_m"]), _num(r["best_peer_rmse_m"])
        nees, rs = _num(r["nees_mean_filter"]), _num(r["rmse_position_smoother_m"])
        ok = r.get("checks", {})
        yield Finding(
            text=(f"Robot {r['robot']}, fitted on {r['fit_on']}, used on {r['test_on']}: filter "
                  f"position RMSE {fmt_quantity(rmse, 'm')}, {fmt_number(rmse / best)} × the "
                  f"better FilterPy peer's {fmt_quantity(best, 'm')}; mean NEES "
                  f"{fmt_number(nees)} (3 dof); the smoother's RMSE "
                  f"{fmt_number(rs / rmse)} × the filter's."),
            value=f"{fmt_number(rmse / best)} × peer, NEES {fmt_number(nees)}",
            claim=(f"RMSE ≤ {fmt_number(share)} × the better peer, NEES ≤ {fmt_number(nees_max)}, "
                   f"smoother ≤ {fmt_number(smooth)} × filter"),
            passed=bool(ok.get("rmse_vs_peer") and ok.get("nees") and ok.get("smoother")),
            source=str(rel / "summary.json"),
            figure=str(rel / "figures" / f"robot{r['robot']}_errors.png"),
            figure_caption=f"Robot {r['robot']}: errors against Vicon with ±2σ")


STUDY_RULES: dict[str, Callable[[Path, Mapping[str, Any]], Iterator[Finding]]] = {
    "speed-jump": _speed_jump, "paper": _paper, "pset-trials": _pset, "estimate": _estimate,
    "fit": _fit, "mrclam": _mrclam}


def _kind(folder: Path) -> tuple[str, Any] | None:
    """(kind, parsed JSON) of a results folder, or None."""
    summary = folder / "summary.json"
    if summary.is_file():
        s = read_json(summary)
        if isinstance(s, Mapping):
            if isinstance(s.get("study"), str) and s["study"] in STUDY_RULES:
                return s["study"], s
            if "variants" in s:
                return "compare", s
            if "runs" in s and "metrics" in s:
                return "montecarlo", s
    if (folder / "metrics.json").is_file():
        m = read_json(folder / "metrics.json")
        if isinstance(m, Mapping):
            return "run", m
    return None


def _safe(rule: Callable[[Path, Mapping[str, Any]], Iterator[Finding]], rel: Path,
          data: Mapping[str, Any], problems: list[str]) -> list[Finding]:
    try:
        return list(rule(rel, data))
    except (ReportInputError, KeyError, TypeError, ValueError, StopIteration,
            ZeroDivisionError) as exc:
        problems.append(f"{rel / 'summary.json'}: a finding could not be read ({exc})")
        return []


def collect(root: Path, max_depth: int = 2) -> tuple[list[Finding], list[str]]:
    """The findings of ``root`` and its study sub-folders, and the problems met on the way
    (a summary that is missing a number becomes a note, never a crash)."""
    found: list[Finding] = []
    problems: list[str] = []
    generic = {"compare": _compare, "montecarlo": _montecarlo, "run": _run}

    def walk(folder: Path, depth: int) -> None:
        try:
            kind = _kind(folder)
        except (OSError, ReportInputError) as exc:
            problems.append(f"{folder.relative_to(root)}: {exc}")
            kind = None
        rel = folder.relative_to(root)
        if kind is not None and kind[0] in STUDY_RULES:
            found.extend(_safe(STUDY_RULES[kind[0]], rel, kind[1], problems))
            return
        if kind is not None and depth == 0:
            found.extend(_safe(generic[kind[0]], rel, kind[1], problems))
        if depth < max_depth:
            try:
                subs = sorted(p for p in folder.iterdir() if p.is_dir()
                              and not p.name.startswith((".", "_")) and p.name != "figures")
            except OSError:
                return
            for d in subs:
                walk(d, depth + 1)

    walk(root, 0)
    order = {"paper": 0, "speed": 1, "pset": 2}
    found.sort(key=lambda f: next((v for k, v in order.items() if f.source.startswith(k)), 3))
    for f in found:  # a figure that is not there is not shown
        if f.figure is not None and not (root / f.figure).is_file():
            f.figure = None
    return found[:MAX_FINDINGS], problems


def verdict_word(f: Finding) -> str:
    return "—" if f.passed is None else ("pass" if f.passed else "fail")


__all__ = ["Finding", "collect", "verdict_word"]
