#!/usr/bin/env bash
# Create and fill the project venv (default: .venv beside this folder's parent).
#
#   tools/setup_venv.sh               set up (skipped if the stamp is current)
#   tools/setup_venv.sh --force       set up even if the stamp is current
#   tools/setup_venv.sh --print-hash  print the setup hash (used by the Makefile)
#
# Steps: python3 -m venv; pip install the pinned requirements.lock; point the
# message wheels' exported CMake include paths at this machine; build and install
# tf2_msgs (msg_defs/tf2_msgs: no wheel exists) and the femtrack interfaces
# (msg_defs/msg) into the venv prefix with plain CMake;
# pip install -e . --no-deps; verify `import femtrack.msg` and a CDR round trip.
# The venv is recreated only when requirements.lock or the interpreter changed.
#
# Environment: PYTHON (interpreter to use, default python3), FEMTRACK_VENV
# (venv path, default <repo>/.venv), JOBS (parallel build jobs, default nproc).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${FEMTRACK_VENV:-$ROOT/.venv}"
PYTHON="${PYTHON:-python3}"
BUILD_DIR="$ROOT/build/venv"
JOBS="${JOBS:-$(nproc 2>/dev/null || echo 2)}"

die() { echo "setup_venv: error: $*" >&2; exit 1; }
log() { echo "setup_venv: $*"; }

# Every input whose change needs a new setup.
setup_inputs() {
  cd "$ROOT"
  printf '%s\n' requirements.lock package.xml CMakeLists.txt pyproject.toml tools/setup_venv.sh
  find msg_defs -type f | LC_ALL=C sort
}

setup_hash() {
  (
    cd "$ROOT"
    command -v "$PYTHON" >/dev/null 2>&1 && "$PYTHON" -c 'import sys; print(sys.version)' || true
    setup_inputs | while IFS= read -r f; do
      printf '%s\n' "$f"
      cat "$f"
    done
  ) | sha256sum | cut -c1-16
}

FORCE=0
case "${1:-}" in
  --print-hash) setup_hash; exit 0 ;;
  --force) FORCE=1 ;;
  "") ;;
  *) die "unknown argument: $1 (use --force or --print-hash)" ;;
esac

HASH="$(setup_hash)"
STAMP="$VENV/.femtrack-setup-$HASH"
if [[ $FORCE == 0 && -f "$STAMP" && -x "$VENV/bin/python" ]]; then
  log "venv up to date ($VENV)"
  exit 0
fi

# --- 0. the machine -----------------------------------------------------------
command -v "$PYTHON" >/dev/null 2>&1 || die "$PYTHON not found; install Python 3.10-3.12 (x86_64)"
"$PYTHON" - <<'EOF' || die "choose another interpreter with PYTHON=/path/to/python3.11 (or 3.12)"
import platform, sys
print(f"setup_venv: {sys.executable} is Python {platform.python_version()} on {sys.platform}/{platform.machine()}")
if not (sys.platform == "linux" and platform.machine() == "x86_64" and (3, 10) <= sys.version_info[:2] <= (3, 12)):
    sys.exit("setup_venv: error: the ROS 2 Jazzy wheels (rclpy 7.1.6) exist only for CPython 3.10-3.12 on x86_64 Linux")
if sys.version_info[:2] < (3, 11):
    sys.exit("setup_venv: error: requirements.lock pins numpy 2.4 / scipy 1.17, which need Python >= 3.11; "
             "use Python 3.11 or 3.12, or regenerate the lock under 3.10 with PYTHON=python3.10 tools/update_lock.sh")
EOF
command -v cc >/dev/null 2>&1 || command -v gcc >/dev/null 2>&1 || die "no C compiler (cc/gcc); e.g. apt-get install build-essential"
command -v c++ >/dev/null 2>&1 || command -v g++ >/dev/null 2>&1 || die "no C++ compiler (c++/g++); e.g. apt-get install build-essential"
command -v make >/dev/null 2>&1 || die "make not found; e.g. apt-get install make"

# --- 1. the venv ----------------------------------------------------------------
LOCK_HASH="$( { "$PYTHON" -c 'import sys; print(sys.version)'; cat "$ROOT/requirements.lock"; } | sha256sum | cut -c1-16)"
if [[ -x "$VENV/bin/python" && -f "$VENV/.femtrack-lock-$LOCK_HASH" ]]; then
  log "reusing $VENV (requirements.lock unchanged)"
else
  log "creating $VENV"
  rm -rf "$VENV"
  "$PYTHON" -m venv "$VENV" || die "python3 -m venv failed (Debian/Ubuntu: apt-get install python3-venv)"
  # --- 2. pinned packages -------------------------------------------------------
  log "installing requirements.lock"
  "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --no-input \
    --require-virtualenv --no-deps -r "$ROOT/requirements.lock"
  # Every transitive dependency must be pinned in the lock: fail if one is missing.
  "$VENV/bin/python" -m pip check >/dev/null 2>&1 || {
    "$VENV/bin/python" -m pip check || true
    die "requirements.lock is incomplete or inconsistent (see pip check above)"
  }
  touch "$VENV/.femtrack-lock-$LOCK_HASH"
fi
rm -f "$VENV"/.femtrack-setup-*

VPY="$VENV/bin/python"
PYVER="$("$VPY" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')"
SITE="$VENV/lib/python$PYVER/site-packages"

# --- 3a. fix the wheels' foreign include paths ------------------------------------
# The message wheels export include dirs of the machine that built them
# (/opt/python/cp3XX-cp3XX/...); CMake refuses to configure until they exist.
log "rewriting foreign include paths in $VENV/share/*/cmake/*.cmake"
"$VPY" - "$VENV" <<'EOF'
import glob, os, re, sys, sysconfig
import numpy
venv = sys.argv[1]
py_inc = sysconfig.get_paths()["include"]
np_inc = numpy.get_include()
if not os.path.isfile(os.path.join(py_inc, "Python.h")):
    sys.exit(f"setup_venv: error: no Python.h in {py_inc}; install the Python development headers (python3-dev)")
numpy_re = re.compile(r"/opt/python/cp3\d+-cp3\d+/lib/python3\.\d+/site-packages/numpy/_core/include")
python_re = re.compile(r"/opt/python/cp3\d+-cp3\d+/include/python3\.\d+")
changed = 0
for path in glob.glob(os.path.join(venv, "share", "*", "cmake", "*.cmake")):
    with open(path, encoding="utf-8") as f:
        text = f.read()
    new = python_re.sub(py_inc, numpy_re.sub(np_inc, text))
    if new != text:
        with open(path, "w", encoding="utf-8") as f:
            f.write(new)
        changed += 1
left = [p for p in glob.glob(os.path.join(venv, "share", "*", "cmake", "*.cmake"))
        if "/opt/python/" in open(p, encoding="utf-8").read()]
if left:
    sys.exit(f"setup_venv: error: foreign paths left in {left}")
print(f"setup_venv: {changed} file(s) rewritten (python include {py_inc}, numpy include {np_inc})")
EOF

# --- 3b. build and install the interfaces into the venv prefix -------------------------
LD_PATH="$VENV/lib"
for d in "$SITE"/ros_*.libs; do [[ -d $d ]] && LD_PATH="$LD_PATH:$d"; done
export LD_LIBRARY_PATH="$LD_PATH${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
export AMENT_PREFIX_PATH="$VENV"
export PATH="$VENV/bin:$PATH"
export _ROS_WHEELS_BOOTSTRAP_COMPLETE=1  # LD_LIBRARY_PATH is already set for child pythons
CMAKE="$(command -v cmake)" || die "cmake not found (it is pinned in requirements.lock)"

# build_package NAME SOURCE BUILD_DIR [CMAKE_ARGS...]: configure, build and install one
# ament_cmake interface package into the venv prefix.
build_package() {
  local name="$1" source="$2" build="$3"
  shift 3
  log "building $name with $("$CMAKE" --version | head -1) in $build"
  if [[ -f "$build/CMakeCache.txt" ]] && ! grep -qxF "CMAKE_INSTALL_PREFIX:PATH=$VENV" "$build/CMakeCache.txt"; then
    rm -rf "$build"  # configured for another venv
  fi
  mkdir -p "$build"
  "$CMAKE" -S "$source" -B "$build" \
    -DCMAKE_BUILD_TYPE=Release \
    -DCMAKE_INSTALL_PREFIX="$VENV" \
    -DCMAKE_PREFIX_PATH="$VENV" \
    -DPython3_EXECUTABLE="$VPY" \
    -DBUILD_TESTING=OFF \
    "$@" \
    > "$build/configure.log" 2>&1 || { cat "$build/configure.log" >&2; die "cmake configure of $source failed"; }
  "$CMAKE" --build "$build" -j "$JOBS" > "$build/build.log" 2>&1 \
    || { tail -50 "$build/build.log" >&2; die "interface build failed (full log: $build/build.log)"; }
  "$CMAKE" --install "$build" > "$build/install.log" 2>&1 \
    || { tail -50 "$build/install.log" >&2; die "interface install of $source failed"; }
}

# tf2_msgs/msg/TFMessage (for /tf) has no wheel: build its one-line definition
# like our own interfaces (same type and hash as the real package, which a full
# ROS install uses instead).
build_package tf2_msgs "$ROOT/msg_defs/tf2_msgs" "$ROOT/build/venv-tf2_msgs"
build_package femtrack "$ROOT" "$BUILD_DIR" -DFEMTRACK_INSTALL_PYTHON_PACKAGES=OFF

# --- 4. the project's Python packages (editable) ------------------------------------------
log "pip install -e . --no-deps"
"$VPY" -m pip install --disable-pip-version-check --no-input --require-virtualenv \
  --no-deps --no-build-isolation -e "$ROOT" > "$BUILD_DIR/pip-editable.log" 2>&1 \
  || { cat "$BUILD_DIR/pip-editable.log" >&2; die "pip install -e . failed"; }

# --- 5. verify ------------------------------------------------------------------------------
log "verifying"
env -u _ROS_WHEELS_BOOTSTRAP_COMPLETE -u LD_LIBRARY_PATH -u AMENT_PREFIX_PATH "$VPY" - <<'EOF'
import rclpy, femtrack.msg  # noqa: F401
from femtrack.msg import Landmark, Landmarks, TrackerState
from geometry_msgs.msg import TransformStamped
from tf2_msgs.msg import TFMessage
from rclpy.serialization import deserialize_message, serialize_message

msg = TrackerState(status=TrackerState.STATUS_LOST, message="check", frame_index=7,
                   shape_weights=[1.0, -2.5], scale=1.1)
msg.covariance[0] = 0.25
back = deserialize_message(serialize_message(msg), TrackerState)
assert back == msg, (back, msg)
lms = Landmarks(landmarks=[Landmark(name="a", u_a=1.0, v_a=2.0, u_b=3.0, v_b=4.0)])
assert deserialize_message(serialize_message(lms), Landmarks) == lms
tf = TFMessage(transforms=[TransformStamped(child_frame_id="femur")])
assert deserialize_message(serialize_message(tf), TFMessage) == tf
import femtrack_core, femtrack_ros  # noqa: F401
print("setup_venv: verified rclpy, femtrack.msg and tf2_msgs.msg (CDR round trips), femtrack_core, femtrack_ros")
EOF

# --- 6. the tracker's Numba kernels, compiled once (cached in the sources' __pycache__) -------
log "compiling the tracker's kernels (about 1.5 min on 2 cores)"
env -u _ROS_WHEELS_BOOTSTRAP_COMPLETE -u LD_LIBRARY_PATH -u AMENT_PREFIX_PATH \
  "$VPY" -m femtrack_core.validation.warmup || die "compiling the tracker's kernels failed"

touch "$STAMP"
log "done: $VENV"
