#!/usr/bin/env bash
# A campaign across containers (images from deploy/docker/build-images.sh): a coordinator and two workers on a
# private Docker network. Artifacts go to a real S3 API: moto's server mode (in memory) on the host, reached from
# the containers through the network's gateway, `--artifacts s3://cacti-e2e/campaign` and the standard AWS_*
# variables (`docker run -e`); the workers mount nothing, only the coordinator keeps its database on a volume.
# `E2E_ARTIFACTS=volume` instead keeps the artifacts on a volume shared by all three (file:///data/artifacts).
# Mid-run one worker is cut off the network (`docker network disconnect`): its leases expire, its jobs run on the
# other worker, and when it is connected again its late reports are refused (the metric cacti_stale_reports_total).
# Then the other worker is stopped with SIGTERM (`docker stop`) and must drain and exit 0. With S3, the objects in
# the bucket are counted at the end: one per job (each bench artifact's bytes derive from its job id).
# Prints what it injected and what it saw; exits non-zero on a failure.
set -euo pipefail
cd "$(dirname "$0")/../.."
C=./target/release/coordinator
mode="${E2E_ARTIFACTS:-s3}"
net=cacti-e2e-$$
data="$(mktemp -d)"
moto_pid=""
cleanup() {
  docker rm -f "$net-coord" "$net-w1" "$net-w2" >/dev/null 2>&1 || true
  docker network rm "$net" >/dev/null 2>&1 || true
  if [ -n "$moto_pid" ]; then kill "$moto_pid" 2>/dev/null || true; fi
  rm -rf "$data"
}
trap cleanup EXIT
docker network create "$net" >/dev/null
case "$mode" in
  s3)
    command -v moto_server >/dev/null 2>&1 || python3 -m pip install -q 'moto[server]'
    gw=$(docker network inspect "$net" -f '{{(index .IPAM.Config 0).Gateway}}')
    s3port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("", 0)); print(s.getsockname()[1])')
    # Bound to the bridge's gateway address only: reachable from the containers and from here, not from outside.
    moto_server -H "$gw" -p "$s3port" >"$data/moto.log" 2>&1 &
    moto_pid=$!
    for _ in $(seq 1 100); do curl -s -o /dev/null "http://$gw:$s3port/" && break; sleep 0.2; done
    curl -s -o /dev/null "http://$gw:$s3port/" || { echo "moto_server did not start:"; cat "$data/moto.log"; exit 1; }
    bucket=cacti-e2e prefix=campaign
    export AWS_ENDPOINT="http://$gw:$s3port" AWS_ALLOW_HTTP=true AWS_ACCESS_KEY_ID=test AWS_SECRET_ACCESS_KEY=test \
      AWS_REGION=us-east-1
    python3 -c 'import boto3, os, sys; boto3.client("s3", endpoint_url=os.environ["AWS_ENDPOINT"]).create_bucket(Bucket=sys.argv[1])' "$bucket"
    store="s3://$bucket/$prefix"
    # What object_store (cacti-proto's artifacts module) reads from the environment, in both containers.
    store_env=(-e AWS_ENDPOINT -e AWS_ALLOW_HTTP -e AWS_ACCESS_KEY_ID -e AWS_SECRET_ACCESS_KEY -e AWS_REGION)
    worker_mounts=()
    echo "artifacts: $store on moto_server at $AWS_ENDPOINT (the network's gateway); workers mount no volume"
    ;;
  volume)
    store=file:///data/artifacts
    store_env=()
    worker_mounts=(-v "$data:/data")
    echo "artifacts: $store on a volume shared by the coordinator and the workers"
    ;;
  *) echo "E2E_ARTIFACTS must be s3 or volume, not \`$mode\`" >&2; exit 2 ;;
esac
docker run -d --name "$net-coord" --network "$net" -p 127.0.0.1::7070 -p 127.0.0.1::9464 -v "$data:/data" \
  "${store_env[@]}" cacti-coordinator serve --listen 0.0.0.0:7070 --insecure --db /data/cacti.db --artifacts "$store" \
  --metrics-listen 0.0.0.0:9464 --lease-ttl-s 3 >/dev/null
port=$(docker port "$net-coord" 7070 | head -1 | sed 's/.*://')
mport=$(docker port "$net-coord" 9464 | head -1 | sed 's/.*://')
url="http://127.0.0.1:$port"
for _ in $(seq 1 50); do $C --coordinator "$url" status >/dev/null 2>&1 && break; sleep 0.2; done
cat > "$data/c.toml" <<'TOML'
[campaign]
name = "containers"
[retry]
max_attempts = 5
backoff_initial_ms = 200
[[bench.stages]]
name = "collect"
count = 60
work = "sleep"
duration_ms = 1000
artifact_bytes = 2048
[[bench.stages]]
name = "train"
count = 6
work = "sleep"
duration_ms = 200
depends_on = ["collect"]
artifact_bytes = 512
TOML
id=$($C --coordinator "$url" submit "$data/c.toml" 2>/dev/null)
for w in w1 w2; do
  docker run -d --name "$net-$w" --network "$net" "${worker_mounts[@]}" "${store_env[@]}" cacti-worker \
    --coordinator "http://$net-coord:7070" --slots 2 --name "$w" --cache-dir /tmp/cache --drain-timeout-s 20 >/dev/null
done
sleep 4
docker network disconnect "$net" "$net-w1"
echo "injected: worker w1 disconnected from the network while holding leases"
sleep 8
expired=$(curl -s "127.0.0.1:$mport/metrics" | awk '$1=="cacti_lease_expirations_total"{print $2}')
docker network connect "$net" "$net-w1"
echo "healed: w1 connected again after 8 s; leases expired meanwhile: $expired"
for _ in $(seq 1 120); do
  st=$($C --coordinator "$url" status "$id" --json | python3 -c 'import json,sys; print(json.load(sys.stdin)["campaigns"][0]["state"])')
  [ "$st" != running ] && break
  sleep 1
done
stale=$(curl -s "127.0.0.1:$mport/metrics" | awk '$1=="cacti_stale_reports_total"{print $2}')
echo "campaign $st; late reports refused as stale: $stale"
t0=$(date +%s.%N)
docker stop -t 30 "$net-w2" >/dev/null
code=$(docker inspect -f '{{.State.ExitCode}}' "$net-w2")
t1=$(date +%s.%N)
echo "docker stop (SIGTERM) on w2: exit code $code after $(python3 -c "print(f'{$t1-$t0:.1f}')") s; its last line: $(docker logs "$net-w2" 2>&1 | tail -1 | cut -c1-160)"
$C --coordinator "$url" workers
objects_ok=true
if [ "$mode" = s3 ]; then
  echo "worker mounts: w1 $(docker inspect -f '{{len .Mounts}}' "$net-w1"), w2 $(docker inspect -f '{{len .Mounts}}' "$net-w2")"
  jobs=$(python3 -c 'import sys, tomllib; print(sum(s["count"] for s in tomllib.load(open(sys.argv[1], "rb"))["bench"]["stages"]))' "$data/c.toml")
  objects=$(python3 - "$bucket" "$prefix/cas/" <<'PY'
import boto3, os, sys
s3 = boto3.client("s3", endpoint_url=os.environ["AWS_ENDPOINT"])
pages = s3.get_paginator("list_objects_v2").paginate(Bucket=sys.argv[1], Prefix=sys.argv[2])
print(sum(len(p.get("Contents", [])) for p in pages))
PY
)
  echo "objects in s3://$bucket/$prefix/cas/: $objects (jobs: $jobs, one artifact each)"
  [ "$objects" = "$jobs" ] || objects_ok=false
fi
[ "$st" = succeeded ] && [ "${expired%.*}" -ge 1 ] && [ "$code" = 0 ] && $objects_ok || { echo "FAILED"; exit 1; }
echo "ok"
