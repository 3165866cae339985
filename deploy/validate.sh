#!/usr/bin/env bash
# Validates everything under deploy/ with the real tools, without a Docker engine:
#   docker compose v2 CLI (`config`), hadolint, shellcheck, promtool (config, rules, rule unit
#   tests, every dashboard query parsed as PromQL), the dashboard's metric names (every metric the
#   server exports, listed in metrics.txt, shown; the list matches src/serve/metrics.rs and, where
#   the binary is built, a live server's /metrics), kustomize
#   (kubectl's) + kubernetes-validate (strict, offline schemas), the container entrypoint's tests,
#   and that compose, Kubernetes and the entrypoint set every `serve` flag by IMLE_VLA_*.
# Installs what it needs: a venv at deploy/.venv-validate (PyPI, pinned in
# requirements-validate.txt) and Debian's `prometheus` package for promtool.
# Exits non-zero if any check fails; every check runs regardless, and a summary line closes.
set -uo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
cd "$here" || exit 1
venv="$here/.venv-validate"
bin="$venv/bin"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

log() { printf '[validate] %s\n' "$*"; }
die() {
  log "setup failed: $*"
  exit 1
}

# ---- tools ------------------------------------------------------------------------------------
stamp="$venv/.requirements"
if [[ ! -x "$bin/python" ]]; then
  python3 -m venv "$venv" || die "python3 -m venv"
fi
if ! cmp -s requirements-validate.txt "$stamp"; then
  log "installing validation tools into $venv"
  "$bin/pip" install --quiet --disable-pip-version-check -r requirements-validate.txt ||
    die "pip install -r requirements-validate.txt"
  cp requirements-validate.txt "$stamp"
fi

apt_install() {
  local sudo=()
  [[ $(id -u) == 0 ]] || sudo=(sudo)
  log "installing Debian package(s): $*"
  "${sudo[@]}" env DEBIAN_FRONTEND=noninteractive apt-get update -qq &&
    "${sudo[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$@" >/dev/null
}
command -v promtool >/dev/null || apt_install prometheus || die "apt-get install prometheus (promtool)"
command -v kubectl >/dev/null || apt_install kubectl || die "kubectl (for kustomize) not installable"

# ---- checks -----------------------------------------------------------------------------------
passed=0
failed=0
failures=()
check() {
  local name=$1
  shift
  local out rc
  out="$("$@" 2>&1)"
  rc=$?
  if ((rc == 0)); then
    passed=$((passed + 1))
    log "PASS $name"
  else
    failed=$((failed + 1))
    failures+=("$name")
    log "FAIL $name (exit $rc)"
  fi
  # Output only for failures, so the log points at what broke.
  if ((rc != 0)) && [[ -n $out ]]; then printf '    %s\n' "${out//$'\n'/$'\n'    }"; fi
}
# A check that must fail: the validators reject a broken copy (so a pass above means something).
check_rejects() {
  local name=$1
  shift
  check "$name" bash -c '! "$@"' _ "$@"
}

# Shell scripts and Dockerfiles.
check "shellcheck deploy/*.sh" "$bin/shellcheck" ./*.sh
check "hadolint Dockerfile Dockerfile.cuda" "$bin/hadolint" --config .hadolint.yaml Dockerfile Dockerfile.cuda
check "entrypoint maps IMLE_VLA_* to serve flags" bash test-entrypoint.sh
dockerfile_expect() {
  "$bin/python" - Dockerfile Dockerfile.cuda <<'PY'
import re, sys
for path in sys.argv[1:]:
    text = re.sub(r"\\\n", " ", open(path).read())
    stages = re.split(r"(?m)^FROM ", text)
    assert len(stages) >= 3, f"{path}: expected a build and a runtime stage"
    final = stages[-1]
    assert re.search(r"(?m)^USER (?!0\b|root\b)\S+", final), f"{path}: runtime must not run as root"
    assert re.search(r"(?m)^EXPOSE 50051 8080 8000$", final), f"{path}: EXPOSE 50051 8080 8000"
    assert re.search(r"(?m)^HEALTHCHECK .*/readyz", final), f"{path}: HEALTHCHECK on /readyz"
    assert "export-default /" in text and "/models/default" in final, f"{path}: built-in model"
    assert "--locked" in text and "cargo build --release" in text, f"{path}: locked release build"
    assert ("--features cuda" in text) == path.endswith(".cuda"), f"{path}: cuda feature"
    assert re.search(r'ENTRYPOINT \["/usr/local/bin/docker-entrypoint.sh"\]', final), path
print("Dockerfiles: multi-stage, non-root, ports, /readyz health check, default model")
PY
}
check "Dockerfiles: stages, user, ports, health check, model" dockerfile_expect
# The binary embeds assets/default-model (src/engine/builtin.rs): the build context must keep its
# safetensors although it drops every other one (the last matching .dockerignore line wins).
dockerignore_expect() {
  "$bin/python" - ../.dockerignore <<'PY'
import sys
lines = [l.strip() for l in open(sys.argv[1]) if l.strip() and not l.startswith("#")]
keep = "!assets/default-model/*.safetensors"
assert keep in lines, f"{sys.argv[1]}: {keep} missing"
if "*.safetensors" in lines:
    assert lines.index(keep) > lines.index("*.safetensors"), "the exception must come after *.safetensors"
print(".dockerignore keeps the embedded model")
PY
}
check ".dockerignore keeps the built-in model's weights" dockerignore_expect

# Compose: the v2 CLI's own parser and schema, default and gpu profile.
compose=("$bin/docker-compose" -f docker-compose.yml)
check "docker compose config" "${compose[@]}" config --quiet
check "docker compose --profile gpu config" "${compose[@]}" --profile gpu config --quiet
compose_expect() {
  "${compose[@]}" --profile gpu config --format json >"$tmp/compose.json" || return 1
  "$bin/python" - "$tmp/compose.json" <<'PY'
import json, sys
c = json.load(open(sys.argv[1]))
s = c["services"]
assert set(s) == {"server", "server-gpu", "prometheus", "grafana"}, set(s)
assert s["server-gpu"]["profiles"] == ["gpu"] and "profiles" not in s["server"]
for name in ("server", "server-gpu"):
    targets = sorted(p["target"] for p in s[name]["ports"])
    assert targets == [8000, 8080, 50051], (name, targets)
    assert any(v["target"] == "/checkpoints" for v in s[name]["volumes"]), name
    assert s[name]["environment"]["IMLE_VLA_CHECKPOINT"], name
dev = s["server-gpu"]["deploy"]["resources"]["reservations"]["devices"][0]
assert dev["driver"] == "nvidia" and "gpu" in dev["capabilities"], dev
assert s["server-gpu"]["build"]["dockerfile"] == "deploy/Dockerfile.cuda"
assert s["server"]["build"]["dockerfile"] == "deploy/Dockerfile"
print("compose: services, ports, checkpoint volume, GPU reservation as expected")
PY
}
check "compose services, ports, volumes, GPU reservation" compose_expect

# Prometheus.
check "promtool check config" promtool check config prometheus/prometheus.yml
check "promtool check rules" promtool check rules prometheus/rules.yml
check "promtool test rules" promtool test rules prometheus/rules_test.yml
prom_targets() {
  grep -q '"server:8080"' prometheus/prometheus.yml && grep -q 'metrics_path: /metrics' prometheus/prometheus.yml
}
check "prometheus scrapes server:8080/metrics" prom_targets

# Grafana: JSON, metric names, every query parsed by promtool, provisioning files.
dash=grafana/dashboards/imle-vla.json
check "dashboard is JSON" "$bin/python" -m json.tool "$dash" /dev/null
check "dashboard shows every listed metric; dashboard and rules use only the server's names" \
  "$bin/python" check_dashboard.py "$dash" prometheus/rules.yml --emit-rules "$tmp/dashboard-queries.yml" \
  --metrics metrics.txt --source ../src/serve/metrics.rs
check "promtool parses every dashboard query" promtool check rules "$tmp/dashboard-queries.yml"
sed 's/imle_vla_queue_depth/imle_vla_queue_len/' "$dash" >"$tmp/bad-dashboard.json"
check_rejects "a dashboard with an unknown metric is rejected" \
  "$bin/python" check_dashboard.py "$tmp/bad-dashboard.json" prometheus/rules.yml --emit-rules "$tmp/x.yml"
{ cat metrics.txt && echo "imle_vla_unshown_total counter"; } >"$tmp/more-metrics.txt"
check_rejects "a listed metric that no panel shows is rejected" \
  "$bin/python" check_dashboard.py "$dash" prometheus/rules.yml --emit-rules "$tmp/x.yml" \
  --metrics "$tmp/more-metrics.txt"
grep -v '^process_threads ' metrics.txt >"$tmp/fewer-metrics.txt"
check_rejects "a metric src/serve/metrics.rs defines but metrics.txt lacks is rejected" \
  "$bin/python" check_dashboard.py "$dash" prometheus/rules.yml --emit-rules "$tmp/x.yml" \
  --metrics "$tmp/fewer-metrics.txt" --source ../src/serve/metrics.rs
provisioning() {
  "$bin/python" - <<'PY'
import json, yaml
ds = yaml.safe_load(open("grafana/provisioning/datasources/prometheus.yml"))["datasources"]
assert [d["uid"] for d in ds] == ["prometheus"] and ds[0]["url"] == "http://prometheus:9090", ds
prov = yaml.safe_load(open("grafana/provisioning/dashboards/imle-vla.yml"))["providers"]
assert prov[0]["options"]["path"] == "/etc/grafana/dashboards", prov
for f in ("k8s/prometheus-adapter/values.yaml", "k8s/monitoring/servicemonitor.yaml"):
    yaml.safe_load(open(f))
adapter = yaml.safe_load(open("k8s/prometheus-adapter/values.yaml"))["rules"]["custom"][0]
assert adapter["name"]["as"] == "imle_vla_queue_depth", adapter
print("grafana provisioning and adapter values parse and point where compose mounts them")
PY
}
check "grafana provisioning / adapter values" provisioning

# Kubernetes: render both kustomizations, validate strictly against the schemas.
render() { kubectl kustomize "$1" >"$2"; }
check "kustomize k8s/base" render k8s/base "$tmp/base.yaml"
check "kustomize k8s/gpu" render k8s/gpu "$tmp/gpu.yaml"
check "kubernetes-validate --strict (base, gpu)" \
  "$bin/kubernetes-validate" --strict --quiet -k 1.30.0 "$tmp/base.yaml" "$tmp/gpu.yaml"
sed 's/readinessProbe:/readinesProbe:/' "$tmp/base.yaml" >"$tmp/bad-k8s.yaml"
check_rejects "a manifest with a misspelt field is rejected" \
  "$bin/kubernetes-validate" --strict --quiet "$tmp/bad-k8s.yaml"
k8s_expect() {
  "$bin/python" - "$tmp/base.yaml" "$tmp/gpu.yaml" <<'PY'
import sys, yaml
def objs(path):
    return {(o["kind"], o["metadata"]["name"]): o for o in yaml.safe_load_all(open(path)) if o}
for path, gpu in ((sys.argv[1], False), (sys.argv[2], True)):
    o = objs(path)
    c = o[("Deployment", "imle-vla")]["spec"]["template"]["spec"]["containers"][0]
    assert c["readinessProbe"]["httpGet"] == {"path": "/readyz", "port": "http"}, c["readinessProbe"]
    assert c["livenessProbe"]["httpGet"] == {"path": "/healthz", "port": "http"}, c["livenessProbe"]
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    assert ports == {"grpc": 50051, "http": 8080, "ws": 8000}, ports
    assert o[("Service", "imle-vla-headless")]["spec"]["clusterIP"] == "None"
    hpa = o[("HorizontalPodAutoscaler", "imle-vla")]["spec"]["metrics"][0]
    assert hpa["pods"]["metric"]["name"] == "imle_vla_queue_depth", hpa
    limits = c["resources"]["limits"]
    assert (limits.get("nvidia.com/gpu") == 1) == gpu, (path, limits)
    assert c["image"].endswith(":cuda" if gpu else ":cpu"), c["image"]
print("k8s: probes, ports, headless Service, HPA metric, GPU request only in the gpu variant")
PY
}
check "k8s probes, services, HPA, GPU variant" k8s_expect

# Every serve flag settable by IMLE_VLA_* in compose, Kubernetes and the entrypoint: the list
# comes from src/cli.rs and, where the binary is built, from `serve --help` too.
server_bin="${IMLE_VLA_BIN:-$here/../target/debug/imle-vla}"
[[ -x $server_bin ]] || server_bin="${CARGO_TARGET_DIR:-$here/../target}/debug/imle-vla"
env_check() {
  "${compose[@]}" --profile gpu config --format json >"$tmp/compose-env.json" || return 1
  local help_args=()
  if [[ -x $server_bin ]]; then
    "$server_bin" serve --help >"$tmp/serve-help.txt" || return 1
    help_args=(--help-text "$tmp/serve-help.txt")
  else
    echo "no built binary at $server_bin: checking against src/cli.rs only"
  fi
  "$bin/python" check_env.py --cli-rs ../src/cli.rs "${help_args[@]}" \
    --compose-json "$tmp/compose-env.json" --k8s "$tmp/base.yaml" "$tmp/gpu.yaml" \
    --entrypoint docker-entrypoint.sh
}
check "compose, k8s and entrypoint set every serve flag by IMLE_VLA_*" env_check
env_check_rejects() {
  "${compose[@]}" --profile gpu config --format json >"$tmp/compose-env.json" || return 1
  grep -v IMLE_VLA_TOKENIZER docker-entrypoint.sh >"$tmp/bad-entrypoint.sh"
  sed '/IMLE_VLA_ROBOT/d' "$tmp/base.yaml" >"$tmp/bad-base.yaml"
  ! "$bin/python" check_env.py --cli-rs ../src/cli.rs --compose-json "$tmp/compose-env.json" \
    --k8s "$tmp/base.yaml" --entrypoint "$tmp/bad-entrypoint.sh" &&
    ! "$bin/python" check_env.py --cli-rs ../src/cli.rs --compose-json "$tmp/compose-env.json" \
      --k8s "$tmp/bad-base.yaml" --entrypoint docker-entrypoint.sh
}
check "a deployment missing a serve variable is rejected" env_check_rejects

# A live server (the built binary, its built-in model, --record) after one answered and one
# undecodable request: its /metrics exports exactly what metrics.txt lists (tests/metrics_exported.rs
# checks the same on the stand-in model in every `cargo test`).
live_metrics() {
  if [[ ! -x $server_bin ]]; then
    echo "no built binary at $server_bin: not scraped (tests/metrics_exported.rs covers it)"
    return 0
  fi
  "$bin/python" - "$server_bin" "$tmp" >"$tmp/live-metrics.txt" <<'PY' || return 1
import base64, json, os, socket, subprocess, sys, time, urllib.error, urllib.request
server, tmp = sys.argv[1], sys.argv[2]
ports = []
for _ in range(3):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    ports.append(s.getsockname()[1])
    s.close()
env = {k: v for k, v in os.environ.items() if not k.startswith("IMLE_VLA_")}
env["XDG_CACHE_HOME"] = os.path.join(tmp, "cache")
log = open(os.path.join(tmp, "live-serve.log"), "wb")
proc = subprocess.Popen(
    [server, "serve", "--host", "127.0.0.1", "--grpc-port", str(ports[0]),
     "--http-port", str(ports[1]), "--ws-port", str(ports[2]),
     "--record", os.path.join(tmp, "live-recording")],
    env=env, stdout=log, stderr=subprocess.STDOUT)
base = f"http://127.0.0.1:{ports[1]}"
def call(path, body=None):
    req = urllib.request.Request(base + path, data=body, headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as e:
        return e.code, e.read().decode()
try:
    t0 = time.time()
    while True:
        if proc.poll() is not None:
            sys.exit(f"the server exited ({proc.returncode}); see {log.name}")
        try:
            if call("/readyz")[0] == 200:
                break
        except OSError:
            pass
        if time.time() - t0 > 120:
            sys.exit("the server was not ready within 120 s")
        time.sleep(0.2)
    meta = json.loads(call("/v1/metadata")[1])
    h, w = meta["image_height"], meta["image_width"]
    image = {"height": h, "width": w, "data": base64.b64encode(bytes(h * w * 3)).decode()}
    ok = {"prompt": "go", "seed": 1, "state": [0.5] * meta["state_dim"],
          "images": {c: image for c in meta["required_cameras"]}}
    status, body = call("/v1/infer", json.dumps(ok).encode())
    assert status == 200, (status, body)
    status, body = call("/v1/infer", b"{not json")
    assert status == 400, (status, body)
    status, text = call("/metrics")
    assert status == 200, status
    print(text)
finally:
    proc.terminate()
    proc.wait(timeout=60)
PY
  "$bin/python" check_dashboard.py "$dash" prometheus/rules.yml --emit-rules "$tmp/x.yml" \
    --metrics metrics.txt --scrape "$tmp/live-metrics.txt"
}
check "a live server's /metrics exports exactly what metrics.txt lists" live_metrics

# The CUDA build script (not run here: it takes ~10+ minutes; see README).
check "build-cuda.sh --help" bash build-cuda.sh --help

echo
if ((failed > 0)); then
  log "failed: ${failures[*]}"
fi
echo "validate: $passed passed, $failed failed"
((failed == 0))
