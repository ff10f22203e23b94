#!/usr/bin/env bash
# Set up the renderer's environment (.venv-render, Python 3.11 with Blender's
# bpy) if it is missing, then render with the given arguments, if any:
#   bash experiments/rendered_scenes/render/render.sh --out renders --scenes 60 --seed 0
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
repo="$(cd "$root/../.." && pwd)"
env="${EPI_ORM_RENDER_ENV:-$repo/.venv-render}"
base="${EPI_ORM_RENDER_BASE_PYTHON:-python3.11}"
case " $* " in
    *" -h "*|*" --help "*)
        if [ -x "$env/bin/python" ]; then
            exec "$env/bin/python" "$root/render/render_lightfields.py" --help
        fi
        echo "usage: bash experiments/rendered_scenes/render/render.sh [--out DIR --scenes N --seed S --size PX --samples N"
        echo "                              --no-denoise --all-views --texture-dir DIR --check-ids]"
        echo "Sets up $env (Python 3.11 with Blender's bpy, ~1 GB) when it is missing,"
        echo "then renders with render/render_lightfields.py (full help once it is set up)."
        exit 0;;
esac
if [ ! -x "$env/bin/python" ] || ! "$env/bin/python" -c "import bpy, imageio, epi_orm_keras" 2>/dev/null; then
    if ! command -v "$base" >/dev/null; then
        echo "error: $base not found; bpy needs CPython 3.11 (set EPI_ORM_RENDER_BASE_PYTHON)" >&2
        exit 2
    fi
    echo "setting up $env (Blender's bpy, ~1 GB) ..."
    "$base" -m venv "$env"
    "$env/bin/python" -m pip install --quiet --upgrade pip
    "$env/bin/python" -m pip install --quiet -r "$root/render/requirements.txt"
    # The package itself, without its deep-learning dependencies (the renderer needs numpy and imageio).
    "$env/bin/python" -m pip install --quiet --no-deps -e "$repo"
fi
if [ "$#" -gt 0 ]; then
    exec "$env/bin/python" "$root/render/render_lightfields.py" "$@"
fi
