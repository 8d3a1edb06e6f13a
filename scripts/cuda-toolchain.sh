#!/usr/bin/env bash
# Installs a CUDA compiler, headers and libraries into one folder, without root, a GPU or a
# driver, from the registries a Debian machine reaches: enough to *compile* the worker with
# `--features cuda` (CI does, see docs/gpu.md). Nothing here runs a GPU.
#
#   scripts/cuda-toolchain.sh 12|13 [PREFIX]     (PREFIX: ~/.cache/groundlab/cuda-<major>)
#   source PREFIX/env.sh                          then cargo build ... --features cuda
#
# CUDA 13 comes whole from PyPI (NVIDIA's `nvidia-cuda-nvcc`, `-crt`, `nvvm`, `-cccl`,
# `-runtime`, `-nvrtc`, `cublas`, `curand` wheels). CUDA 12's PyPI wheels carry ptxas but not
# the nvcc driver, cicc, cudafe++ or fatbinary; those come from Debian's own CUDA 12 package
# (trixie's non-free `nvidia-cuda-toolkit`, unpacked, not installed: its binaries need only
# glibc), and everything else from PyPI. The versions are the oldest each major line that the
# candle/cudarc pair supports, so that the built kernels load on the oldest drivers of that
# line (a PTX file needs a driver at least as new as the nvcc that wrote it).
#
# The one piece no registry ships is libcuda, the driver: a link stub is generated from the
# driver functions cudarc binds, each returning CUDA_ERROR_NO_DEVICE (100), with the driver's
# soname libcuda.so.1, so the binary loads the real driver wherever one is installed.
set -euo pipefail

major=${1:?usage: cuda-toolchain.sh 12|13 [PREFIX]}
prefix=${2:-${XDG_CACHE_HOME:-$HOME/.cache}/groundlab/cuda-$major}
here=$(cd "$(dirname "$0")/.." && pwd)

case $major in
  12)
    # nvcc 12.4.131 (Debian trixie's package) with the PyPI pieces of the same release.
    wheels=(nvidia-cuda-runtime-cu12==12.4.127 nvidia-cuda-nvcc-cu12==12.4.131
            nvidia-cuda-nvrtc-cu12==12.4.127 nvidia-cuda-cccl-cu12==12.4.127.post1
            nvidia-cublas-cu12==12.4.5.8 nvidia-curand-cu12==10.3.5.147)
    deb_version=12.4.131
    ;;
  13)
    wheels=(nvidia-cuda-nvcc==13.0.88 nvidia-cuda-crt==13.0.88 nvidia-nvvm==13.0.88
            nvidia-cuda-runtime==13.0.96 nvidia-cuda-nvrtc==13.0.88 nvidia-cuda-cccl==13.0.85
            nvidia-cublas==13.0.2.14 nvidia-curand==10.4.0.35)
    ;;
  *) echo "cuda-toolchain.sh: CUDA major version must be 12 or 13, not \`$major\`" >&2; exit 2 ;;
esac

if [[ -x $prefix/bin/nvcc && -f $prefix/env.sh && -f $prefix/.complete ]]; then
  echo "CUDA $major toolchain already in $prefix"
  exit 0
fi
rm -rf "$prefix"
mkdir -p "$prefix"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

echo "CUDA $major: downloading ${#wheels[@]} wheels from PyPI"
python3 -m pip download --quiet --disable-pip-version-check --no-deps -d "$work/wheels" "${wheels[@]}"
for w in "$work"/wheels/*.whl; do python3 -m zipfile -e "$w" "$work/unpacked"; done

mkdir -p "$prefix/bin" "$prefix/include" "$prefix/lib/stubs" "$prefix/nvvm"
if [[ $major == 13 ]]; then
  # The wheels share one tree, nvidia/cu13, in the toolkit's own layout.
  cp -a "$work"/unpacked/nvidia/cu13/. "$prefix/"
else
  for part in cuda_runtime cuda_nvcc cuda_nvrtc cuda_cccl cublas curand; do
    src="$work/unpacked/nvidia/$part"
    [[ -d $src/include ]] && cp -a "$src/include/." "$prefix/include/"
    [[ -d $src/lib ]] && cp -a "$src/lib/." "$prefix/lib/"
  done
  cp -a "$work/unpacked/nvidia/cuda_nvcc/nvvm/." "$prefix/nvvm/"
  cp -a "$work/unpacked/nvidia/cuda_nvcc/bin/." "$prefix/bin/"

  # The nvcc driver and its front ends from Debian's package of the same release. The pool
  # path is read from the index, so a rebuilt package is found; another release is refused.
  index=http://deb.debian.org/debian/dists/trixie/non-free/binary-amd64/Packages.xz
  echo "CUDA 12: nvcc from Debian trixie non-free ($index)"
  curl -fsSL --retry 3 -o "$work/Packages.xz" "$index"
  read -r filename version < <(xz -dc "$work/Packages.xz" | awk '
    /^Package: /{p=$2} p=="nvidia-cuda-toolkit" && /^Version:/{v=$2}
    p=="nvidia-cuda-toolkit" && /^Filename:/{f=$2} /^$/{if (f!="") {print f, v; exit} p=""}')
  if [[ ${version:-} != "$deb_version"* ]]; then
    echo "cuda-toolchain.sh: Debian trixie's nvidia-cuda-toolkit is \`${version:-missing}\`, not $deb_version" >&2
    exit 1
  fi
  curl -fsSL --retry 3 -o "$work/toolkit.deb" "http://deb.debian.org/debian/$filename"
  dpkg-deb -x "$work/toolkit.deb" "$work/deb"
  tk="$work/deb/usr/lib/nvidia-cuda-toolkit"
  cp -a "$tk/bin/nvcc" "$tk/bin/cicc" "$tk/bin/crt" "$prefix/bin/"
  for b in cudafe++ fatbinary nvlink bin2c ptxas; do cp -a "$work/deb/usr/bin/$b" "$prefix/bin/"; done
  mkdir -p "$prefix/nvvm/libdevice"
  cp -a "$tk/libdevice/." "$prefix/nvvm/libdevice/"
  # nvcc reads its paths from nvcc.profile beside it; Debian's points into /usr.
  cat > "$prefix/bin/nvcc.profile" <<'EOF'
TOP              = $(_HERE_)/..
NVVMIR_LIBRARY_DIR = $(TOP)/nvvm/libdevice
LD_LIBRARY_PATH += $(TOP)/lib:
PATH            += $(_HERE_):
INCLUDES        +=  "-I$(TOP)/include" $(_SPACE_)
LIBRARIES        =+ $(_SPACE_) "-L$(TOP)/lib/stubs" "-L$(TOP)/lib"
EOF
fi
# Wheels keep no file modes: the tools must be executable.
chmod +x "$prefix"/bin/* "$prefix"/nvvm/bin/* 2>/dev/null || true
find "$prefix" -name '__init__.py' -delete
find "$prefix" -name '__pycache__' -prune -exec rm -rf {} +

# Unversioned names for the linker (-lcublas finds libcublas.so), as the toolkit's -dev
# packages provide; the binary records the versioned sonames.
(cd "$prefix/lib" && for f in lib*.so.*; do
  base=${f%%.so.*}.so
  [[ -e $base ]] || ln -s "$f" "$base"
done)

# libcuda: a stub from the driver functions cudarc binds (its generated bindings), found
# through cargo so that it follows the locked cudarc version.
bindings=$(cd "$here" && cargo metadata --format-version 1 --locked --features groundlab-worker/cuda | python3 -c '
import json, sys, os
meta = json.load(sys.stdin)
paths = [p["manifest_path"] for p in meta["packages"] if p["name"] == "cudarc"]
# candle-core uses the newest of the locked cudarc versions
paths.sort(key=lambda p: [int(x) for x in os.path.basename(os.path.dirname(p)).split("-")[-1].split(".")])
print(os.path.join(os.path.dirname(paths[-1]), "src", "driver", "sys", "mod.rs"))')
[[ -f $bindings ]] || { echo "cuda-toolchain.sh: cudarc's driver bindings not found (run cargo fetch)" >&2; exit 1; }
# The error-text functions answer, so that an error reads "no CUDA driver" wherever the
# binary meets the stub instead of the driver.
grep -oE 'pub unsafe fn cu[A-Za-z0-9_]+' "$bindings" | awk '{print $4}' | sort -u |
  grep -vxE 'cuGetErrorString|cuGetErrorName' |
  awk '{print "int " $1 "(void) { return 100; }"}' > "$work/libcuda_stub.c"
cat >> "$work/libcuda_stub.c" <<'EOF'
int cuGetErrorName(int e, const char **s) { *s = "CUDA_ERROR_NO_DEVICE"; return 0; }
int cuGetErrorString(int e, const char **s) {
  *s = "no CUDA driver: this is groundlab's link stub (scripts/cuda-toolchain.sh); the binary needs NVIDIA's libcuda.so.1";
  return 0;
}
EOF
cc -shared -fPIC -O0 -Wl,-soname,libcuda.so.1 -o "$prefix/lib/stubs/libcuda.so" "$work/libcuda_stub.c"
ln -sf libcuda.so "$prefix/lib/stubs/libcuda.so.1"
echo "libcuda link stub: $(wc -l < "$work/libcuda_stub.c") driver functions (CUDA_ERROR_NO_DEVICE)"

cat > "$prefix/env.sh" <<EOF
# CUDA $major toolchain for compiling groundlab's worker with --features cuda (scripts/cuda-toolchain.sh).
export CUDA_ROOT="$prefix"
export PATH="$prefix/bin:\$PATH"
export LIBRARY_PATH="$prefix/lib:$prefix/lib/stubs\${LIBRARY_PATH:+:\$LIBRARY_PATH}"
export CPATH="$prefix/include\${CPATH:+:\$CPATH}"
# No GPU to ask: candle's kernels are compiled for this compute capability (H100 = 90).
export CUDA_COMPUTE_CAP="\${CUDA_COMPUTE_CAP:-90}"
EOF
touch "$prefix/.complete"
"$prefix/bin/nvcc" --version | tail -2
echo "CUDA $major toolchain in $prefix ($(du -sh "$prefix" | cut -f1)); source $prefix/env.sh"
