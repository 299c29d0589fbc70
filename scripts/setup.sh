#!/usr/bin/env bash
# Idempotent set-up on Debian 12: system packages (as root), then .venv with mi-opacorr.
#
# Dr.Jit's LLVM backend needs libLLVM >= 16; Debian 12 ships 14/15 by default and with 15 the
# JIT aborts the process, so libllvm19 is installed from Debian's own repositories.
set -euo pipefail
cd "$(dirname "$0")/.."

have_llvm() {  # a libLLVM-<16..99>.so that Dr.Jit's search finds
  local f
  for f in /usr/lib/*/libLLVM-1[6-9].so /usr/lib/*/libLLVM-[2-9][0-9].so /usr/lib/libLLVM-1[6-9].so; do
    [ -e "$f" ] && return 0
  done
  return 1
}

missing=()
if [ -z "${DRJIT_LIBLLVM_PATH:-}" ] && ! have_llvm; then
  missing+=(libllvm19)
fi
command -v python3 >/dev/null 2>&1 || missing+=(python3)
python3 -c "import ensurepip, venv" >/dev/null 2>&1 || missing+=(python3-venv)
# the viewer's page is tested in a real browser: Debian's chromium (no downloads at run time)
command -v chromium >/dev/null 2>&1 || missing+=(chromium)

if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" != 0 ]; then
    echo "setup.sh: missing system packages: ${missing[*]}; run as root or: sudo apt-get install -y ${missing[*]}" >&2
    exit 1
  fi
  echo "setup.sh: installing ${missing[*]}"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq "${missing[@]}" >/dev/null
fi

[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q --disable-pip-version-check -e ".[test,figures,distributed,io,viewer]"
