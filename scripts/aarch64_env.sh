#!/usr/bin/env bash
# Build (once, cached) an emulated aarch64 Python with the runtime's base dependencies, to run
# the torch-free runtime as it runs on an ARM board: qemu user mode (qemu-aarch64-static), Debian
# bookworm's arm64 python3.11 unpacked with dpkg -x, and aarch64 wheels of numpy, OpenCV and
# onnxruntime from PyPI. Idempotent: a second run with the same spec does nothing.
#
# Prints the path of ENV/python, a wrapper that runs the emulated interpreter with the checkout
# and the wheels on its path (e.g. `$(bash scripts/aarch64_env.sh) -m runtime.batch_infer ...`).
#
# onnxruntime: 1.27.0 is the newest aarch64 wheel that imports under qemu 7.2 here; 1.28.0 to
# 1.32.0 die with SIGSEGV on import (while probing the CPU). It is used for this check only; the
# x86-64 host keeps its own. Set POSELECTR_AARCH64_ORT to try another.
# Needs: Debian/Ubuntu with apt (run as root the first time, for qemu-user-static and the arm64
# package lists), and network access to the Debian and PyPI registries (first run only).
set -euo pipefail
ENV_DIR=${POSELECTR_AARCH64_ENV:-${XDG_CACHE_HOME:-$HOME/.cache}/poselectr/aarch64}
ORT=${POSELECTR_AARCH64_ORT:-1.27.0}
PY=python3.11
DEBS="python3.11-minimal libpython3.11-minimal libpython3.11-stdlib libc6 zlib1g libexpat1 libffi8
  libssl3 libstdc++6 libgcc-s1 libbz2-1.0 liblzma5 libgomp1 libsqlite3-0 libuuid1 libncursesw6
  libtinfo6 libreadline8 libcrypt1 libnsl2 libtirpc3 libdb5.3 libgssapi-krb5-2 libkrb5-3
  libk5crypto3 libkrb5support0 libcom-err2 libkeyutils1"
WHEELS="numpy<2.3 opencv-python-headless onnxruntime==$ORT"
SPEC="2 debian-bookworm-arm64 $PY | $WHEELS"
HOST_PIP=${HOST_PIP:-$(command -v pip3 || command -v pip)}

say() { echo "aarch64_env: $*" >&2; }
die() { say "error: $*"; exit 1; }

if [ -f "$ENV_DIR/spec" ] && [ "$(cat "$ENV_DIR/spec")" = "$SPEC" ] && [ -x "$ENV_DIR/python" ]; then
  echo "$ENV_DIR/python"; exit 0
fi

if ! command -v qemu-aarch64-static >/dev/null; then
  command -v apt-get >/dev/null || die "qemu-aarch64-static is missing and there is no apt-get: install qemu user mode (qemu-user-static) with your package manager"
  [ "$(id -u)" = 0 ] || die "qemu-aarch64-static is missing: run 'sudo apt-get install qemu-user-static' (or this script as root)"
  say "installing qemu-user-static"
  apt-get install -y -q qemu-user-static >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q qemu-user-static >/dev/null; }
fi

mkdir -p "$ENV_DIR"
rm -rf "$ENV_DIR/root" "$ENV_DIR/site" "$ENV_DIR/debs" "$ENV_DIR/spec"
mkdir -p "$ENV_DIR/debs" "$ENV_DIR/root"
if ! dpkg --print-foreign-architectures | grep -qx arm64; then
  [ "$(id -u)" = 0 ] || die "apt does not list arm64 packages: run 'sudo dpkg --add-architecture arm64 && sudo apt-get update' (or this script as root)"
  say "adding the arm64 package lists"
  dpkg --add-architecture arm64
  apt-get update -q >/dev/null
fi
say "downloading the arm64 interpreter and libraries"
pkgs=""
for p in $DEBS; do pkgs="$pkgs $p:arm64"; done
# shellcheck disable=SC2086
(cd "$ENV_DIR/debs" && apt-get download -q $pkgs >/dev/null 2>&1) || {
  [ "$(id -u)" = 0 ] && apt-get update -q >/dev/null
  # shellcheck disable=SC2086
  (cd "$ENV_DIR/debs" && apt-get download -q $pkgs >/dev/null) || die "apt-get download of the arm64 packages failed"
}
for f in "$ENV_DIR"/debs/*.deb; do dpkg -x "$f" "$ENV_DIR/root"; done
rm -rf "$ENV_DIR/debs"
say "installing aarch64 wheels: $WHEELS"
# shellcheck disable=SC2086
"$HOST_PIP" install -q --disable-pip-version-check --no-warn-script-location \
  --platform manylinux2014_aarch64 --platform manylinux_2_28_aarch64 --platform manylinux_2_17_aarch64 \
  --python-version 3.11 --implementation cp --only-binary=:all: --target "$ENV_DIR/site" $WHEELS \
  2> >(grep -v "Running pip as the 'root' user" >&2) || die "pip could not fetch the aarch64 wheels"
cat > "$ENV_DIR/python" <<W
#!/usr/bin/env bash
# The emulated aarch64 interpreter (made by scripts/aarch64_env.sh) with the aarch64 wheels on
# its path, and the checkout POSELECTR_CHECKOUT names before them (default: the current folder).
export PYTHONPATH="\${POSELECTR_CHECKOUT:-\$PWD}:$ENV_DIR/site"
exec qemu-aarch64-static -L "$ENV_DIR/root" "$ENV_DIR/root/usr/bin/$PY" "\$@"
W
chmod +x "$ENV_DIR/python"
"$ENV_DIR/python" -c "import platform, numpy, cv2, onnxruntime; assert platform.machine() == 'aarch64'" \
  2>/dev/null || die "the emulated interpreter does not import numpy, cv2 and onnxruntime $ORT; try POSELECTR_AARCH64_ORT=<older version>"
echo "$SPEC" > "$ENV_DIR/spec"
say "ready: $ENV_DIR ($(du -sh "$ENV_DIR" | cut -f1))"
echo "$ENV_DIR/python"
