#!/usr/bin/env bash
# deploy/slurm/worker.sbatch for real, against the single-node cluster of local-cluster.sh: a coordinator on this
# machine, a small campaign, two workers started as a Slurm job array; the campaign must finish, then `scancel`
# (SIGTERM) must drain the workers, which the coordinator then lists as gone. Run as root.
set -euo pipefail
cd "$(dirname "$0")/../.."
bash deploy/slurm/local-cluster.sh start >/dev/null
C="$PWD/target/release/coordinator"
dir="$(mktemp -d)"
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
url="http://127.0.0.1:$port"
"$C" serve --listen "127.0.0.1:$port" --db "$dir/cacti.db" --artifacts "file://$dir/artifacts" > "$dir/coord.log" 2>&1 &
cpid=$!
trap 'scancel --name=cacti-worker >/dev/null 2>&1 || true; kill $cpid 2>/dev/null || true; rm -rf "$dir"' EXIT
for _ in $(seq 1 50); do "$C" --coordinator "$url" status >/dev/null 2>&1 && break; sleep 0.2; done
printf '[campaign]\nname = "slurm"\n[[bench.stages]]\nname = "a"\ncount = 40\nwork = "sleep"\nduration_ms = 300\nartifact_bytes = 256\n[[bench.stages]]\nname = "b"\ncount = 4\nwork = "noop"\ndepends_on = ["a"]\n' > "$dir/c.toml"
id=$("$C" --coordinator "$url" submit "$dir/c.toml" 2>/dev/null)
job=$(sbatch --parsable --array=0-1 --cpus-per-task=1 --mem=256M --output="$dir/slurm-%A_%a.out" \
  --export="ALL,CACTI_COORDINATOR=$url,CACTI_WORKER_BIN=$PWD/target/release/worker" deploy/slurm/worker.sbatch)
echo "submitted Slurm array job $job (2 tasks)"
for _ in $(seq 1 120); do
  st=$("$C" --coordinator "$url" status "$id" --json | python3 -c 'import json,sys; print(json.load(sys.stdin)["campaigns"][0]["state"])')
  [ "$st" != running ] && break
  sleep 1
done
squeue -h -j "$job" -o '%i %T %R'
"$C" --coordinator "$url" workers
echo "campaign $st"
scancel --full --signal=TERM "$job"   # --full: the batch script itself (exec'd into the worker), as at the time limit
for _ in $(seq 1 60); do [ -z "$(squeue -h -j "$job")" ] && break; sleep 0.5; done
sleep 1
"$C" --coordinator "$url" workers
tail -n1 "$dir"/slurm-*.out
gone=$("$C" --coordinator "$url" workers --json | python3 -c 'import json,sys; w=json.load(sys.stdin)["workers"]; print(sum(x["state"]=="gone" for x in w), len(w))')
echo "workers gone after scancel: $gone"
[ "$st" = succeeded ] && [ "$gone" = "2 2" ] || { echo FAILED; exit 1; }
echo ok
