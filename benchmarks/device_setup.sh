#!/usr/bin/env bash
# On a GPU machine that has jax, flax, optax and chex but no internet: install, from the wheels
# carried in .whl/ (and its subfolders), the distributions that are not installed there yet,
# into /tmp/site, without touching what is installed. Source it, so PYTHONPATH stays set:
#
#     source benchmarks/device_setup.sh && python benchmarks/mjx_throughput.py --json
#
# Fill .whl/ on a machine with internet access (Python 3.12 wheels, no dependencies):
#     pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
#         --platform manylinux_2_28_x86_64 --platform manylinux2014_x86_64 -d .whl NAME==VERSION
missing=$(python3 - <<'PY'
import glob
import importlib.metadata as md
import os

for wheel in sorted(glob.glob(".whl/**/*.whl", recursive=True)):
    name = os.path.basename(wheel).split("-")[0]
    try:
        md.version(name)
    except md.PackageNotFoundError:
        print(wheel)
PY
)
if [ -n "$missing" ]; then
    echo "device_setup: installing $(echo "$missing" | xargs -n1 basename | cut -d- -f1 | xargs)"
    # shellcheck disable=SC2086
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
        --target /tmp/site \
        $missing || return 1 2>/dev/null || exit 1
fi
export PYTHONPATH="/tmp/site:${PYTHONPATH:-}"
export PYTHONUNBUFFERED=1
python3 -c "import jax, mujoco, brax; print('device_setup: jax', jax.__version__, \
'mujoco', mujoco.__version__, 'brax', brax.__version__, jax.devices())"
