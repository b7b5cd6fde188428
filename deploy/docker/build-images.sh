#!/usr/bin/env bash
# Builds the CACTI images with no registry: a Debian bookworm base made by debootstrap (minbase, plus CA
# certificates and Mesa's software Vulkan driver so CPU nodes render) imported with `docker import`, then two thin
# images on top that carry this checkout's release binaries (built here by deploy/setup.sh; the base is the same
# Debian release as this machine, so the glibc matches).
#   bash deploy/docker/build-images.sh          -> images cacti-base:bookworm, cacti-coordinator, cacti-worker
set -euo pipefail
cd "$(dirname "$0")/../.."
MIRROR="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
ROOTFS="${ROOTFS:-/tmp/cacti-rootfs}"
if ! docker image inspect cacti-base:bookworm >/dev/null 2>&1; then
  command -v debootstrap >/dev/null 2>&1 || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap; }
  rm -rf "$ROOTFS"
  debootstrap --variant=minbase --include=ca-certificates,libvulkan1,mesa-vulkan-drivers bookworm "$ROOTFS" "$MIRROR"
  rm -rf "$ROOTFS"/var/cache/apt/archives/*.deb "$ROOTFS"/var/lib/apt/lists/*
  tar -C "$ROOTFS" -c . | docker import - cacti-base:bookworm
  rm -rf "$ROOTFS"
fi
if [ ! -x target/release/coordinator ] || [ ! -x target/release/worker ]; then
  source deploy/setup.sh
fi
ctx="$(mktemp -d)"
trap 'rm -rf "$ctx"' EXIT
cp target/release/coordinator target/release/worker "$ctx/"
cp -r deploy/campaigns "$ctx/campaigns"
cp deploy/docker/Dockerfile.coordinator deploy/docker/Dockerfile.worker "$ctx/"
docker build -q -f "$ctx/Dockerfile.coordinator" -t cacti-coordinator "$ctx"
docker build -q -f "$ctx/Dockerfile.worker" -t cacti-worker "$ctx"
docker images --format '{{.Repository}}:{{.Tag}} {{.Size}}' | grep '^cacti'
