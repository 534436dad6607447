#!/usr/bin/env bash
# One-time (idempotent) set-up of what ogd builds and runs with on a fresh Debian 12 machine:
#   - Debian packages: Open MPI (the `mpi` crate links it), libclang (its bindgen), a C++ compiler;
#   - a project-local virtual environment with torch==2.11.0, whose libtorch `tch` 0.24 builds against;
#   - .ogd/env, the environment the build and the binary need (sourced by the Makefile).
# Fast when already done: every step checks first.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)
TORCH_VERSION=2.11.0
VENV=${OGD_VENV:-$root/.venv}

say() { printf '[bootstrap] %s\n' "$*" >&2; }

# --- Debian packages -------------------------------------------------------------------------
pkgs=(libopenmpi-dev openmpi-bin libclang-dev clang pkg-config)
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  say "installing Debian packages: ${missing[*]}"
  SUDO=""
  if [ "$(id -u)" -ne 0 ]; then
    command -v sudo >/dev/null || { say "need root or sudo to install ${missing[*]}"; exit 1; }
    SUDO=sudo
  fi
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

# --- Python venv with torch (libtorch for tch) -----------------------------------------------
if [ ! -x "$VENV/bin/python" ]; then
  say "creating virtual environment $VENV"
  python3 -m venv "$VENV"
fi
have=$("$VENV/bin/python" -c 'import importlib.metadata as m; print(m.version("torch"))' 2>/dev/null || true)
if [ "${have%%+*}" != "$TORCH_VERSION" ]; then
  say "installing torch==$TORCH_VERSION into $VENV (about 3 GB, a few minutes)"
  "$VENV/bin/pip" install -q --disable-pip-version-check "torch==$TORCH_VERSION"
fi
# The reference tools the tests call (PEFT loading what ogd saves, protobuf parsing the challenge
# submission, the openai client talking to `ogd serve`, TensorBoard reading the event files); pinned to the versions the fixtures were made with
# (tensorboard 2.20: the later ones are generated for protobuf >= 6.33.6).
REF_PKGS=(transformers==5.27.1 peft==0.22.0 protobuf==6.33.2 openai==3.69.1 tensorboard==2.20.0)
if ! "$VENV/bin/python" -c 'import importlib.metadata as m; assert m.version("transformers") == "5.27.1" and m.version("peft") == "0.22.0" and m.version("protobuf") == "6.33.2" and m.version("openai") == "3.69.1" and m.version("tensorboard") == "2.20.0"' 2>/dev/null; then
  say "installing ${REF_PKGS[*]} into $VENV (reference checks)"
  "$VENV/bin/pip" install -q --disable-pip-version-check "${REF_PKGS[@]}"
fi
site=$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
# The CUDA runtime headers' crt/ folder, which torch's wheels leave out: ops/build.rs compiles the CUDA
# graph shim (ops/csrc/graph.cpp) against them (1 MB, headers only).
if [ ! -f "$site/nvidia/cu13/include/crt/host_config.h" ]; then
  say "installing nvidia-cuda-crt==13.0.88 into $VENV (CUDA headers for the CUDA graph shim)"
  "$VENV/bin/pip" install -q --disable-pip-version-check --no-deps "nvidia-cuda-crt==13.0.88"
fi
torch_dir="$site/torch"
[ -f "$torch_dir/lib/libtorch.so" ] || { say "libtorch.so not found under $torch_dir/lib"; exit 1; }

# --- run-time library folder: cudarc looks for libnccl.so, the wheel ships libnccl.so.2 -------
mkdir -p .ogd/lib
nccl=$(ls "$site"/nvidia/nccl/lib/libnccl.so.2 2>/dev/null | head -n1 || true)
[ -n "$nccl" ] && ln -sfn "$nccl" .ogd/lib/libnccl.so
nvrtc_dir=$(dirname "$(ls "$site"/nvidia/cu*/lib/libnvrtc.so* 2>/dev/null | head -n1)" 2>/dev/null || true)

cat > .ogd/env.new <<ENV
# written by scripts/bootstrap.sh; sourced by the Makefile
export LIBTORCH=$torch_dir
unset LIBTORCH_USE_PYTORCH
export LD_LIBRARY_PATH=$root/.ogd/lib:${nvrtc_dir:+$nvrtc_dir:}$torch_dir/lib\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}
export OGD_PYTHON=$VENV/bin/python
export OMPI_ALLOW_RUN_AS_ROOT=1
export OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
ENV
mv .ogd/env.new .ogd/env
say "ready: torch $TORCH_VERSION at $torch_dir"
