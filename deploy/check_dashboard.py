"""Check the Grafana dashboard and the Prometheus rules against the server's metric names.

The server exports a fixed set of metrics (names below, base units). A panel or rule that names
any other `imle_vla_*` series would silently show nothing, so this fails on it. It also writes
every panel query into a Prometheus rules file, so `promtool check rules` parses each one as
PromQL (Grafana's `$__rate_interval` and template variables replaced by plain values).

Usage: python3 deploy/check_dashboard.py DASHBOARD.json RULES.yml --emit-rules OUT.yml
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Any

import yaml

COUNTERS = {
    "imle_vla_requests_total",
    "imle_vla_forward_passes_total",
    "imle_vla_actions_total",
    "imle_vla_batches_total",
}
HISTOGRAMS = {
    "imle_vla_request_duration_seconds",
    "imle_vla_queue_duration_seconds",
    "imle_vla_backbone_duration_seconds",
    "imle_vla_head_duration_seconds",
    "imle_vla_batch_size",
}
GAUGES = {
    "imle_vla_inference_hz",
    "imle_vla_action_throughput",
    "imle_vla_queue_depth",
    "imle_vla_open_streams",
}
SERIES = (
    COUNTERS
    | GAUGES
    | {h + s for h in HISTOGRAMS for s in ("_bucket", "_sum", "_count")}
)

# What the dashboard must show (issue 6): each needs its metric in at least one panel.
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

TOKEN = re.compile(r"\bimle_vla[a-zA-Z0-9_:]*")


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


def check_dashboard(dash: dict[str, Any], errors: list[str]) -> list[str]:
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
                errors.append(f"panel {title!r}: query names no imle_vla metric: {e}")
            for name in bad_names(e, SERIES):
                errors.append(f"panel {title!r}: unknown metric {name!r} in {e}")
            exprs.append(e)
    for var in dash.get("templating", {}).get("list", []):
        q = var.get("query", "")
        q = q.get("query", "") if isinstance(q, dict) else q
        for name in bad_names(q, SERIES):
            errors.append(f"variable {var.get('name')!r}: unknown metric {name!r}")
    joined = "\n".join(exprs)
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


def check_rules(rules: dict[str, Any], errors: list[str]) -> None:
    entries = [r for g in rules.get("groups", []) for r in g.get("rules", [])]
    allowed = SERIES | {r["record"] for r in entries if "record" in r}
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
    args = ap.parse_args(argv)
    errors: list[str] = []
    dash = json.loads(args.dashboard.read_text())
    if dash.get("uid") != "imle-vla":
        errors.append(f"dashboard uid {dash.get('uid')!r}, expected 'imle-vla'")
    exprs = check_dashboard(dash, errors)
    check_rules(yaml.safe_load(args.rules.read_text()), errors)
    emit_rules(exprs, args.emit_rules)
    for e in errors:
        print(f"check_dashboard: {e}", file=sys.stderr)
    if errors:
        return 1
    print(
        f"check_dashboard: {len(panels_of(dash))} panels, {len(exprs)} queries, "
        f"metric names OK; queries written to {args.emit_rules} for promtool"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
