#!/usr/bin/env bash
# Installs what dashflow needs on Debian 12 with Rust already installed. Idempotent: a second
# run only checks. Debian packages: a C toolchain and pkg-config (zstd is built from source by
# its crate); GStreamer 1.22 with the base, good, bad and libav plugins (video decoding) and its
# command-line tools (the tests make small videos with gst-launch-1.0); fontconfig, FreeType and
# the DejaVu fonts (the text of `dashflow stats --plot` figures); ffmpeg, the independent
# decoder the video tests and the comparison script measure against; procps (`kill`: the
# incremental tests stop runs with SIGTERM and SIGINT); iproute2 (`ip netns`: a test runs one
# pipeline as two hosts in two network namespaces). Python tools for the
# tests: pyarrow (independent Parquet reader), numpy, cantools (independent CAN decoder for the
# comparison script and demo-data generator), onnx (writes the reference models) and
# PyYAML and jsonschema (the pipeline files against `dashflow pipeline-schema`, as an editor
# checks them); moto's standalone S3 server (the object-storage tests start one on a loopback
# port, with boto3 to upload their fleets); deltalake (delta-rs) and polars, the independent
# Delta Lake readers the tests read `output.format: delta` tables back with; onnxruntime 1.31.1, whose wheel ships the libonnxruntime.so.1.31.1 that the `infer` stage loads
# (ort is built with `load-dynamic`: nothing is downloaded at build time) and that the tests
# compare dashflow's outputs against.
#
# With --train, also the training environment `.venv-train` (a virtual environment of the
# project's own, never the system Python): PyTorch from PyPI (with its CUDA libraries, a few GB;
# training runs on CPU without a GPU), numpy, pyarrow, PyYAML, onnx and onnxruntime, and the
# project's training package `dashflow_train` (scripts/models, installed editable), for
# scripts/models/cpu_recipe.sh and `dashflow-train` (docs/TRAINING.md). scripts/test.sh always
# asks for it.
set -euo pipefail
train=0
for arg in "$@"; do
  case "$arg" in
    --train) train=1 ;;
    *) echo "usage: scripts/setup.sh [--train]" >&2; exit 2 ;;
  esac
done

need_apt=()
for pkg in build-essential pkg-config python3 python3-pip libfontconfig1-dev libfreetype-dev fonts-dejavu-core \
  libgstreamer1.0-dev libgstreamer-plugins-base1.0-dev gstreamer1.0-plugins-base \
  gstreamer1.0-plugins-good gstreamer1.0-plugins-bad gstreamer1.0-libav gstreamer1.0-tools ffmpeg procps iproute2; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need_apt+=("$pkg")
done
if [ ${#need_apt[@]} -gt 0 ]; then
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}"
fi

py=python3
pkgs=("pyarrow>=15" "numpy>=1.24" "cantools==45.1.0" "onnx>=1.16" "onnxruntime==1.31.1" "pyyaml>=6" "jsonschema>=4" "moto[server]==5.2.1" "deltalake==1.7.0" "polars==1.44.2")
if ! $py -c "import pyarrow, numpy, cantools, onnx, onnxruntime, yaml, jsonschema, moto.server, boto3, deltalake, polars; assert onnxruntime.__version__ == '1.31.1'" 2>/dev/null; then
  # Debian's system Python refuses pip installs without this flag (PEP 668); a pyenv or venv
  # Python ignores it.
  $py -m pip install --quiet --disable-pip-version-check --break-system-packages "${pkgs[@]}" 2>/dev/null \
  || $py -m pip install --quiet --disable-pip-version-check "${pkgs[@]}"
fi
$py -c "import pyarrow, cantools, onnxruntime, os; print('setup ok: pyarrow', pyarrow.__version__, '/ cantools', cantools.__version__, '/ onnxruntime', onnxruntime.__version__, 'at', os.path.join(os.path.dirname(onnxruntime.__file__), 'capi'))"

if [ "$train" = 1 ]; then
  venv="$(cd "$(dirname "$0")/.." && pwd)/.venv-train"
  tpkgs=("torch==2.5.1" "numpy>=1.24,<2.3" "pyarrow>=15" "onnx>=1.16" "onnxruntime==1.31.1" "pyyaml>=6")
  if ! "$venv/bin/python" -c "import torch, numpy, pyarrow, onnx, onnxruntime, yaml; assert torch.__version__.startswith('2.5.1')" 2>/dev/null; then
    [ -x "$venv/bin/python" ] || $py -m venv "$venv"
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check "${tpkgs[@]}"
  fi
  # The training package itself (scripts/models/pyproject.toml), editable: `dashflow-train` and
  # `import dashflow_train` in the environment, without touching sys.path.
  if ! "$venv/bin/python" -c "import dashflow_train, os, sys; sys.exit(os.path.dirname(dashflow_train.__file__) != os.path.realpath(sys.argv[1]))" "$(dirname "$0")/models/dashflow_train" 2>/dev/null; then
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps -e "$(dirname "$0")/models"
  fi
  "$venv/bin/python" -c "import torch; print('setup ok: training environment', '$venv', '/ torch', torch.__version__, '/ cuda' if torch.cuda.is_available() else '/ cpu only')"
fi
