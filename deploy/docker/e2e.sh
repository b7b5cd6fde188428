#!/usr/bin/env bash
# A campaign across containers (images from deploy/docker/build-images.sh): a coordinator and two workers on a
# private Docker network, artifacts on a shared volume. Mid-run one worker is cut off the network (`docker network
# disconnect`): its leases expire, its jobs run on the other worker, and when it is connected again its late
# reports are refused (the metric cacti_stale_reports_total). Then the other worker is stopped with SIGTERM
# (`docker stop`) and must drain and exit 0. Prints what it injected and what it saw; exits non-zero on a failure.
set -euo pipefail
cd "$(dirname "$0")/../.."
C=./target/release/coordinator
net=cacti-e2e-$$
data="$(mktemp -d)"
cleanup() {
  docker rm -f "$net-coord" "$net-w1" "$net-w2" >/dev/null 2>&1 || true
  docker network rm "$net" >/dev/null 2>&1 || true
  rm -rf "$data"
}
trap cleanup EXIT
docker network create "$net" >/dev/null
docker run -d --name "$net-coord" --network "$net" -p 127.0.0.1::7070 -p 127.0.0.1::9464 -v "$data:/data" \
  cacti-coordinator serve --listen 0.0.0.0:7070 --insecure --db /data/cacti.db --artifacts file:///data/artifacts \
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
  docker run -d --name "$net-$w" --network "$net" -v "$data:/data" cacti-worker \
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
[ "$st" = succeeded ] && [ "${expired%.*}" -ge 1 ] && [ "$code" = 0 ] || { echo "FAILED"; exit 1; }
echo "ok"
