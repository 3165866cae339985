"""Check the Grafana dashboard and the Prometheus rules against the server's metrics.

The server exports a fixed set of metrics, listed with their types in `deploy/metrics.txt`
(defined once in `src/serve/metrics.rs`; `tests/metrics_exported.rs` checks the list against a
live /metrics). This fails when
- a panel or rule names a series the server does not export (it would silently show nothing);
- a listed metric appears in no panel (an operator could not see it);
- the list and `src/serve/metrics.rs` disagree (`--source`), or a scrape of a running server
  (`--scrape FILE`, /metrics text) exports a metric the list lacks or lacks one it lists.
It also writes every panel query into a Prometheus rules file, so `promtool check rules` parses
each one as PromQL (Grafana's `$__rate_interval` and template variables replaced by plain
values).

Usage: python3 deploy/check_dashboard.py DASHBOARD.json RULES.yml --emit-rules OUT.yml
           [--metrics deploy/metrics.txt] [--source src/serve/metrics.rs] [--scrape METRICS.txt]
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Any

import yaml

HERE = Path(__file__).resolve().parent
KINDS = {"counter", "gauge", "histogram"}


def read_list(path: Path) -> dict[str, str]:
    """`deploy/metrics.txt`: name -> type."""
    out: dict[str, str] = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        if len(fields) != 2 or fields[1] not in KINDS:
            raise SystemExit(f"{path}:{n}: expected `name counter|gauge|histogram`: {line!r}")
        out[fields[0]] = fields[1]
    return out


def series_of(metrics: dict[str, str]) -> set[str]:
    """The series names a query may use: histograms as `_bucket`, `_sum`, `_count`."""
    out: set[str] = set()
    for name, kind in metrics.items():
        if kind == "histogram":
            out |= {name + s for s in ("_bucket", "_sum", "_count")}
        else:
            out.add(name)
    return out


def source_names(path: Path) -> set[str]:
    """Metric names defined as constants in src/serve/metrics.rs."""
    const = re.compile(r'pub const [A-Z0-9_]+: &str = "((?:imle_vla|process)_[a-z0-9_]+)";')
    return set(const.findall(path.read_text()))


def scraped(text: str) -> dict[str, str]:
    """name -> type of every `# TYPE` line of a /metrics scrape."""
    out: dict[str, str] = {}
    for line in text.splitlines():
        if line.startswith("# TYPE "):
            _, _, name, kind = line.split(maxsplit=3)
            out[name] = kind.strip()
    return out


# What the dashboard must show (issue 6), beyond every listed metric somewhere.
REQUIRED = {
    "inference Hz per head": "imle_vla_inference_hz",
    "action throughput": "imle_vla_action_throughput",
    "request latency percentiles": "imle_vla_request_duration_seconds_bucket",
    "queue time": "imle_vla_queue_duration_seconds_bucket",
    "batch size": "imle_vla_batch_size_",
    "queue depth": "imle_vla_queue_depth",
    "open streams": "imle_vla_open_streams",
}
QUANTILES = ("0.5", "0.95", "0.99")

TOKEN = re.compile(r"\b(?:imle_vla|process)_[a-zA-Z0-9_:]*|\bimle_vla:[a-zA-Z0-9_:]*")


def bad_names(expr: str, allowed: set[str]) -> list[str]:
    return [t for t in TOKEN.findall(expr) if t not in allowed]


def panels_of(dash: dict[str, Any]) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    for p in dash.get("panels", []):
        out.append(p)
        out.extend(p.get("panels", []))  # panels collapsed inside rows
    return out


def as_promql(expr: str) -> str:
    expr = expr.replace("$__rate_interval", "1m").replace("$__interval", "1m")
    return re.sub(r"\$\{?[a-zA-Z_]+\}?", ".*", expr)


def check_dashboard(
    dash: dict[str, Any], metrics: dict[str, str], errors: list[str]
) -> list[str]:
    allowed = series_of(metrics)
    exprs: list[str] = []
    ids: set[int] = set()
    for p in panels_of(dash):
        title = p.get("title", "?")
        if p.get("type") == "row":
            continue
        pid = p.get("id")
        if not isinstance(pid, int) or pid in ids:
            errors.append(f"panel {title!r}: missing or duplicate id {pid!r}")
        else:
            ids.add(pid)
        ds = p.get("datasource", {})
        if ds.get("uid") != "prometheus":
            errors.append(
                f"panel {title!r}: datasource uid {ds.get('uid')!r}, not 'prometheus'"
            )
        targets = [t.get("expr", "") for t in p.get("targets", [])]
        if not targets or not all(targets):
            errors.append(f"panel {title!r}: a target without a PromQL expression")
        for e in targets:
            if not TOKEN.search(e):
                errors.append(f"panel {title!r}: query names no server metric: {e}")
            for name in bad_names(e, allowed):
                errors.append(f"panel {title!r}: unknown metric {name!r} in {e}")
            exprs.append(e)
    for var in dash.get("templating", {}).get("list", []):
        q = var.get("query", "")
        q = q.get("query", "") if isinstance(q, dict) else q
        for name in bad_names(q, allowed):
            errors.append(f"variable {var.get('name')!r}: unknown metric {name!r}")
    joined = "\n".join(exprs)
    used = set(TOKEN.findall(joined))
    for name, kind in sorted(metrics.items()):
        if not used & series_of({name: kind}):
            errors.append(f"the server exports {name} ({kind}) but no panel shows it")
    for what, metric in REQUIRED.items():
        if metric not in joined:
            errors.append(f"dashboard shows no {what} ({metric})")
    if "by (head)" not in joined or "imle_vla_inference_hz" not in joined:
        errors.append("inference Hz is not broken down per head")
    for quant in QUANTILES:
        if not any(
            f"histogram_quantile({quant}," in e
            and "imle_vla_request_duration_seconds" in e
            for e in exprs
        ):
            errors.append(f"no p{quant} of imle_vla_request_duration_seconds")
    return exprs


def check_rules(
    rules: dict[str, Any], metrics: dict[str, str], errors: list[str]
) -> None:
    entries = [r for g in rules.get("groups", []) for r in g.get("rules", [])]
    allowed = series_of(metrics) | {r["record"] for r in entries if "record" in r}
    for r in entries:
        name = r.get("record") or r.get("alert")
        for metric in bad_names(str(r.get("expr", "")), allowed):
            errors.append(f"rule {name!r}: unknown metric {metric!r}")


def emit_rules(exprs: list[str], out: Path) -> None:
    lines = ["groups:", "  - name: dashboard-queries", "    rules:"]
    for i, e in enumerate(exprs):
        lines.append(f"      - record: dashboard:query_{i}")
        lines.append(f"        expr: {json.dumps(as_promql(e))}")
    out.write_text("\n".join(lines) + "\n")


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dashboard", type=Path)
    ap.add_argument("rules", type=Path)
    ap.add_argument("--emit-rules", type=Path, required=True)
    ap.add_argument("--metrics", type=Path, default=HERE / "metrics.txt")
    ap.add_argument("--source", type=Path, help="src/serve/metrics.rs, to check the list against")
    ap.add_argument("--scrape", type=Path, help="/metrics text of a running server")
    args = ap.parse_args(argv)
    errors: list[str] = []
    metrics = read_list(args.metrics)
    if args.source:
        defined = source_names(args.source)
        for name in sorted(defined - set(metrics)):
            errors.append(f"{args.source} defines {name}, {args.metrics} does not list it")
        for name in sorted(set(metrics) - defined):
            errors.append(f"{args.metrics} lists {name}, {args.source} does not define it")
    if args.scrape:
        live = {
            n: k
            for n, k in scraped(args.scrape.read_text()).items()
            if n.startswith(("imle_vla_", "process_"))
        }
        for name in sorted(set(live) - set(metrics)):
            errors.append(f"the server exports {name}, {args.metrics} does not list it")
        for name in sorted(set(metrics) - set(live)):
            errors.append(f"{args.metrics} lists {name}, the scraped server does not export it")
        for name in sorted(set(live) & set(metrics)):
            if live[name] != metrics[name]:
                errors.append(f"{name}: exported as {live[name]}, listed as {metrics[name]}")
    dash = json.loads(args.dashboard.read_text())
    if dash.get("uid") != "imle-vla":
        errors.append(f"dashboard uid {dash.get('uid')!r}, expected 'imle-vla'")
    exprs = check_dashboard(dash, metrics, errors)
    check_rules(yaml.safe_load(args.rules.read_text()), metrics, errors)
    emit_rules(exprs, args.emit_rules)
    for e in errors:
        print(f"check_dashboard: {e}", file=sys.stderr)
    if errors:
        return 1
    print(
        f"check_dashboard: {len(metrics)} metrics, each shown; {len(panels_of(dash))} panels, "
        f"{len(exprs)} queries, metric names OK; queries written to {args.emit_rules} for promtool"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
