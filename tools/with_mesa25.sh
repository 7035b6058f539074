#!/usr/bin/env bash
# Run a command against Mesa 25 (llvmpipe) from Debian bookworm-backports, without installing it:
#     tools/with_mesa25.sh python -m pytest -q
# The packages are downloaded once (apt, no root changes: a private apt state) and unpacked into
# $MRVIEWER_MESA25 (default ~/.cache/mrviewer/mesa25); EGL, GLX and the DRI drivers are then taken
# from there through LD_LIBRARY_PATH and the glvnd vendor file. Debian 12 (bookworm) x86-64 only.
set -euo pipefail
root=${MRVIEWER_MESA25:-$HOME/.cache/mrviewer/mesa25}
lib=$root/usr/lib/x86_64-linux-gnu
if [ ! -e "$lib/libEGL_mesa.so.0" ]; then
    work=$(mktemp -d)
    trap 'rm -rf "$work"' EXIT
    mkdir -p "$work/lists/partial" "$work/cache/archives/partial" "$root"
    printf 'deb http://deb.debian.org/debian bookworm main\ndeb http://deb.debian.org/debian bookworm-backports main\n' \
        > "$work/sources.list"
    opts=(-o "Dir::Etc::SourceList=$work/sources.list" -o Dir::Etc::SourceParts=/dev/null
          -o "Dir::State::Lists=$work/lists" -o "Dir::Cache=$work/cache" -o Debug::NoLocking=1
          -o APT::Sandbox::User=root)
    apt-get "${opts[@]}" update -qq
    apt-get "${opts[@]}" install -y -qq --download-only -t bookworm-backports \
        libgl1-mesa-dri libegl-mesa0 libglx-mesa0 libgbm1
    for f in "$work"/cache/archives/*.deb; do dpkg -x "$f" "$root"; done
fi
export LD_LIBRARY_PATH=$lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
export __EGL_VENDOR_LIBRARY_FILENAMES=$root/usr/share/glvnd/egl_vendor.d/50_mesa.json
export LIBGL_DRIVERS_PATH=$lib/dri GBM_BACKENDS_PATH=$lib/gbm
exec "$@"
