#!/bin/sh
# Print the path of a working CPython of the version given (e.g. 3.13), or explain and fail.
# Blender 5.1 and newer embed Python 3.13, so the bpy 5.1 test environment needs one; pyenv shims that
# are not activated do not count (they print an error instead of running).
set -eu
v="$1"
for p in "$(command -v "python$v" 2>/dev/null || true)" "$HOME"/.pyenv/versions/"$v"*/bin/"python$v" \
         /usr/local/bin/"python$v" /usr/bin/"python$v"; do
    if [ -n "$p" ] && [ -x "$p" ] && "$p" -c "import sys; assert sys.version_info[:2] == tuple(map(int, '$v'.split('.')))" 2>/dev/null; then
        echo "$p"
        exit 0
    fi
done
echo "find-python.sh: no working python$v found (Debian 13: apt-get install python$v python$v-venv;" \
     "or pyenv install $v); set PYTHON313=/path/to/python$v" >&2
exit 1
