#!/usr/bin/env python3
"""Every `imle-vla serve` flag can be set through its IMLE_VLA_* variable in each deployment.

The flags and their variables come from the CLI itself: src/cli.rs (`ServeArgs` and the global
`--log-format`: each field's `#[arg(long, env = "...")]`) and, when a built binary is given,
`imle-vla serve --help` (clap's own `--flag ... [env: NAME]` lines), which must agree with the
source. Then each place that configures the server must name exactly that set:
  - docker-compose.yml's `x-server-env` (as `docker compose config` renders it for both servers),
  - the Kubernetes Deployment (ConfigMap keys plus the container's `env`, rendered by kustomize),
  - docker-entrypoint.sh's flag mapping (variable and flag name both).

    check_env.py --cli-rs ../src/cli.rs --compose-json c.json --k8s base.yaml [gpu.yaml ...]
                 [--help-text help.txt] [--entrypoint docker-entrypoint.sh]

Exits 1 listing every difference.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import yaml

NON_FLAG_VARS = {"RUST_LOG"}  # environment the server reads that is not a flag


def flags_from_cli_rs(text: str) -> dict[str, str]:
    """{env var: --flag} for `ServeArgs`'s fields and the global `--log-format`."""
    out: dict[str, str] = {}
    serve = re.search(r"pub struct ServeArgs \{(.*?)\n\}", text, re.S)
    cli = re.search(r"pub struct Cli \{(.*?)\n\}", text, re.S)
    if not serve or not cli:
        raise SystemExit("src/cli.rs: struct ServeArgs or Cli not found")
    for block, only_global in ((serve.group(1), False), (cli.group(1), True)):
        for attrs, field in re.findall(r"#\[arg\(([^\n]*)\)\]\s*pub (\w+):", block):
            if only_global and "global = true" not in attrs:
                continue
            env = re.search(r'env = "([A-Z0-9_]+)"', attrs)
            if "long" not in attrs:
                continue
            flag = "--" + field.replace("_", "-")
            if env is None:
                out[f"<no env for {flag}>"] = flag
            else:
                out[env.group(1)] = flag
        if not only_global:
            fields = re.findall(r"pub (\w+):", block)
            if len(fields) != len(re.findall(r"#\[arg\(", block)):
                raise SystemExit("src/cli.rs: a ServeArgs field without #[arg(...)]")
    return out


def flags_from_help(text: str) -> dict[str, str]:
    """{env var: --flag} from clap's help: `--flag <V>  ... [env: NAME=...]` (may wrap)."""
    out: dict[str, str] = {}
    flag: str | None = None
    for line in text.splitlines():
        m = re.match(r"\s+(?:-\w, )?(--[a-z0-9-]+)", line)
        if m:
            flag = m.group(1)
        env = re.search(r"\[env: ([A-Z0-9_]+)", line)
        if env and flag:
            out[env.group(1)] = flag
    return out


def compose_vars(path: Path) -> dict[str, set[str]]:
    services = json.loads(path.read_text())["services"]
    return {
        name: {k for k in services[name].get("environment", {}) if k.startswith("IMLE_VLA_")}
        for name in ("server", "server-gpu")
        if name in services
    }


def k8s_vars(path: Path) -> set[str]:
    objs = [o for o in yaml.safe_load_all(path.read_text()) if o]
    maps = {o["metadata"]["name"]: o for o in objs if o["kind"] == "ConfigMap"}
    (deploy,) = [o for o in objs if o["kind"] == "Deployment"]
    (c,) = deploy["spec"]["template"]["spec"]["containers"]
    names = {e["name"] for e in c.get("env", [])}
    for src in c.get("envFrom", []):
        names |= set(maps[src["configMapRef"]["name"]]["data"])
    return {n for n in names if n.startswith("IMLE_VLA_")}


def entrypoint_mapping(path: Path) -> dict[str, str]:
    body = re.search(r"mapping=\((.*?)\n\)", path.read_text(), re.S)
    if not body:
        raise SystemExit(f"{path}: no mapping=( ... ) array")
    return dict(re.findall(r'"(IMLE_VLA_[A-Z0-9_]+) (--[a-z0-9-]+)', body.group(1)))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cli-rs", type=Path, required=True)
    p.add_argument("--help-text", type=Path)
    p.add_argument("--compose-json", type=Path, required=True)
    p.add_argument("--k8s", type=Path, nargs="+", required=True)
    p.add_argument("--entrypoint", type=Path, required=True)
    a = p.parse_args()
    problems: list[str] = []
    cli = flags_from_cli_rs(a.cli_rs.read_text())
    problems += [f"src/cli.rs: {flag} has no env name" for k, flag in cli.items() if k[0] == "<"]
    if len(cli) < 20:
        problems.append(f"src/cli.rs: only {len(cli)} serve flags found; the parser is stale")
    if a.help_text is not None:
        helped = flags_from_help(a.help_text.read_text())
        if helped != cli:
            problems.append(f"`serve --help` and src/cli.rs disagree: help {helped}, src {cli}")
    want = set(cli)

    def compare(where: str, have: set[str]) -> None:
        have = have - NON_FLAG_VARS
        if missing := sorted(want - have):
            problems.append(f"{where}: missing {missing}")
        if extra := sorted(have - want):
            problems.append(f"{where}: not serve flags {extra}")

    for service, names in compose_vars(a.compose_json).items():
        compare(f"docker-compose.yml service {service}", names)
    for path in a.k8s:
        compare(f"kubernetes {path.name}", k8s_vars(path))
    mapping = entrypoint_mapping(a.entrypoint)
    compare("docker-entrypoint.sh", set(mapping))
    for var, flag in sorted(mapping.items()):
        if var in cli and cli[var] != flag:
            problems.append(f"docker-entrypoint.sh: {var} maps to {flag}, the CLI says {cli[var]}")
    for line in problems:
        print(line, file=sys.stderr)
    if not problems:
        src = "src/cli.rs and serve --help" if a.help_text else "src/cli.rs"
        print(f"{len(want)} serve flags ({src}): compose, kubernetes and the entrypoint set each")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
