#!/usr/bin/env bash
# Mends a torch-ngp peer bundle made by ../shared/tools/peer/make-bundle.sh (read-only here) for the GPU
# machine, where its first run (2026-12-25, H200) found two faults:
#   - torch-ngp's backend.py builds its extensions as _grid_encoder and _sh_encoder, but the bundle looked for
#     _gridencoder and _shencoder (the names of a pip install): "extensions built but not importable" after
#     every build, and the driver refused to start;
#   - torch-ngp imports the pip names (`import _gridencoder`) and falls back to backend.py's JIT `load()`,
#     which without TORCH_EXTENSIONS_DIR builds everything again under ~/.cache (~150 s) inside the timed run;
#   - (second run) the aliases imported a built extension before torch: "libc10.so: cannot open shared object".
# This script makes the bundle check the built names, aliases the pip names to the built modules in the
# driver, and points TORCH_EXTENSIONS_DIR at the built extensions for the run. Idempotent.
#   bash benchmarks/peer_patch.sh [BUNDLE]     (default .gpu/peer)
set -euo pipefail
B=${1:-.gpu/peer}
[ -f "$B/run_peer.sh" ] && [ -f "$B/peer_driver.py" ] || { echo "peer_patch: no bundle at $B" >&2; exit 2; }
R="$B/run_peer.sh"; D="$B/peer_driver.py"
chmod u+w "$R" "$D"
sed -i 's/^EXT_MODS=(_raymarching _gridencoder _shencoder).*/EXT_MODS=(_raymarching _grid_encoder _sh_encoder)   # the names backend.py builds them under/' "$R"
sed -i 's/^import _raymarching, _gridencoder, _shencoder$/import _raymarching, _grid_encoder, _sh_encoder/' "$R"
sed -i 's/_raymarching.__file__, _gridencoder.__file__, _shencoder.__file__/_raymarching.__file__, _grid_encoder.__file__, _sh_encoder.__file__/' "$R"
if ! grep -q '^export TORCH_EXTENSIONS_DIR="\$EXT"' "$R"; then
  sed -i 's/^export PYTHONUNBUFFERED=1$/export PYTHONUNBUFFERED=1\nexport TORCH_EXTENSIONS_DIR="$EXT"  # a JIT load() finds the built extensions/' "$R"
fi
sed -i 's/("_raymarching", "_gridencoder", "_shencoder")/("_raymarching", "_grid_encoder", "_sh_encoder")/g' "$D"
if ! grep -q 'PEER_PIP_ALIASES' "$D"; then
  python3 - "$D" <<'PY'
import sys
path = sys.argv[1]
s = open(path).read()
anchor = '''                raise RuntimeError(f"compiled extension {m} not found under {ext}; run run_peer.sh (it builds/restores them)")
'''
alias = anchor + '''        import torch  # PEER_TORCH_FIRST: the extensions link against torch's libc10.so
        for pip_name, built in (("_gridencoder", "_grid_encoder"), ("_shencoder", "_sh_encoder")):  # PEER_PIP_ALIASES
            if importlib.util.find_spec(built) is not None:
                sys.modules.setdefault(pip_name, importlib.import_module(built))
'''
if s.count(anchor) != 1:
    sys.exit("peer_patch: the driver's extension check is not where expected")
open(path, "w").write(s.replace(anchor, alias))
PY
fi
if ! grep -q PEER_TORCH_FIRST "$D"; then  # a bundle mended before the torch import was added
  sed -i 's/^\(        \)for pip_name, built in \(.*PEER_PIP_ALIASES\)$/\1import torch  # PEER_TORCH_FIRST: the extensions link against torch'"'"'s libc10.so\n\1for pip_name, built in \2/' "$D"
fi
grep -q '_grid_encoder _sh_encoder' "$R" && grep -q 'TORCH_EXTENSIONS_DIR="$EXT"' "$R" && grep -q PEER_PIP_ALIASES "$D" \
  && grep -q PEER_TORCH_FIRST "$D" \
  || { echo "peer_patch: a patch did not apply" >&2; exit 1; }
python3 -m py_compile "$D" && bash -n "$R"
( cd "$B" && find . -type f ! -name SHA256SUMS ! -path './prebuilt/*' ! -name '*.pyc' -print0 | sort -z | xargs -0 sha256sum > SHA256SUMS )
echo "peer_patch: $B mended"
