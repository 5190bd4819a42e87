#!/usr/bin/env bash
# Set up ihn-cli in ./.venv (the first time) and run one thing with it.
#
#   ./scripts/bootstrap.sh demo    align the example pair (writes out/warped.png, out/overlay.png)
#   ./scripts/bootstrap.sh test    run the test suite
#   ./scripts/bootstrap.sh setup   only install (everything, as for test)
#
# demo installs the light set (the package alone: the onnx engine, no torch); test and setup
# everything (torch, the train and openvino extras, the test tools).
# Needs python3 (3.10 or later) with its venv module. torch is installed as the CPU build: from a
# local wheel when pip is configured with a local source (find-links or a file:// index) that holds
# torch 2.13.0+cpu, else from PyTorch's CPU index. A plain `pip install torch` would pull a
# multi-GB CUDA build from PyPI.
set -euo pipefail

TORCH_VERSION="2.13.0"
TORCH_CPU_INDEX="https://download.pytorch.org/whl/cpu"
PYTHON="${PYTHON:-python3}"

cd "$(dirname "$0")/.."

die() { echo "Error: $*" >&2; exit 1; }

make_venv() {
    [ -x .venv/bin/python ] && return 0
    command -v "$PYTHON" >/dev/null || die "$PYTHON not found (install Python 3.10 or later)"
    "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 10))' \
        || die "Python 3.10 or later is needed, $PYTHON is $("$PYTHON" -V 2>&1)"
    echo "== creating .venv" >&2
    "$PYTHON" -m venv .venv \
        || die "could not create .venv (on Debian/Ubuntu: apt-get install python3-venv)"
}

# True when pip's configuration or environment names a local source (a folder or a file:// URL).
local_source_configured() {
    local v
    for v in "${PIP_FIND_LINKS:-}" "${PIP_INDEX_URL:-}" "${PIP_EXTRA_INDEX_URL:-}"; do
        case "$v" in /* | file:*) return 0 ;; esac
    done
    .venv/bin/pip config list 2>/dev/null | grep -Eq "(find-links|index-url)='(/|file:)"
}

# True when the configured sources resolve torch==$TORCH_VERSION to a local +cpu wheel.
local_cpu_torch() {
    local_source_configured || return 1
    .venv/bin/pip install --quiet --dry-run --no-deps --report - "torch==$TORCH_VERSION" 2>/dev/null \
        | .venv/bin/python -c '
import json, sys
items = json.load(sys.stdin).get("install", [])
ok = any(i["metadata"]["name"].lower() == "torch" and "+cpu" in i["metadata"]["version"]
         and i["download_info"]["url"].startswith("file:") for i in items)
sys.exit(0 if ok else 1)'
}

# install light: the package alone (no torch). install full: torch's CPU build, then every extra.
install() {
    local mode="$1" stamp have
    make_venv
    if [ "$mode" = full ] && ! .venv/bin/python -c 'import torch' 2>/dev/null; then
        if local_cpu_torch; then
            echo "== installing torch $TORCH_VERSION (CPU) from the local wheel pip is configured with" >&2
            .venv/bin/pip install --quiet "torch==$TORCH_VERSION"
        else
            echo "== installing torch $TORCH_VERSION (CPU) from $TORCH_CPU_INDEX" >&2
            .venv/bin/pip install --quiet "torch==$TORCH_VERSION" --index-url "$TORCH_CPU_INDEX"
        fi
    fi
    # (Re)install the package whenever pyproject.toml (its dependencies) changed since the last time;
    # a full install serves the light set too.
    stamp="$(sha256sum pyproject.toml | cut -d' ' -f1)"
    have="$(cat .venv/.ihn-pyproject 2>/dev/null || true)"
    if [ "$have" = "full $stamp" ] || { [ "$mode" = light ] && [ "$have" = "light $stamp" ]; }; then
        .venv/bin/python -c 'import ihn_cli' 2>/dev/null && return 0
    fi
    if [ "$mode" = full ]; then
        echo "== installing ihn-cli (editable) with every extra and the test tools" >&2
        .venv/bin/pip install --quiet -e '.[test]'
    else
        echo "== installing ihn-cli (editable), the light set: the onnx engine, no torch" >&2
        .venv/bin/pip install --quiet -e .
    fi
    echo "$mode $stamp" > .venv/.ihn-pyproject
}

case "${1:-}" in
    setup)
        install full
        ;;
    demo)
        install light
        mkdir -p out
        .venv/bin/ihn align examples/coffee_src.jpg examples/coffee_tgt.jpg \
            -o out/warped.png --overlay out/overlay.png --format text
        echo "wrote out/warped.png and out/overlay.png; the true corners: examples/coffee_gt.json" >&2
        ;;
    test)
        install full
        shift
        .venv/bin/python -m pytest -q "$@"
        ;;
    *)
        echo "usage: $0 demo|test|setup" >&2
        exit 2
        ;;
esac
