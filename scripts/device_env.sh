# Source this on the offline GPU machine from the repo root: installs the carried wheel folders given as
# arguments (default .whl) into /tmp/site once per machine, registers the plugin through nerfstudio's env
# variables and builds gsplat's CUDA kernels (cached in ~/.cache/torch_extensions: a warm machine skips both).
#   source scripts/device_env.sh .whl .whlx
if [ ! -f /tmp/site/.installed ]; then
  for d in "${@:-.whl}"; do
    python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site "$d"/*.whl || return 1
  done
  [ -f .whl/sitecustomize.py ] && cp .whl/sitecustomize.py /tmp/site/
  touch /tmp/site/.installed
fi
export PATH=/tmp/site/bin:$PATH PYTHONPATH=/tmp/site:$PWD TORCH_CUDA_ARCH_LIST=9.0 MAX_JOBS=16 \
  TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1 PYTHONUNBUFFERED=1
export NERFSTUDIO_METHOD_CONFIGS="ulfloc=ulfloc_ns.method_configs:ulfloc"
export NERFSTUDIO_DATAPARSER_CONFIGS="posed-colmap-data=ulfloc_ns.dataparsers.specs:posed_colmap,sevenscenes-data=ulfloc_ns.dataparsers.specs:sevenscenes,twelvescenes-data=ulfloc_ns.dataparsers.specs:twelvescenes,cambridge-data=ulfloc_ns.dataparsers.specs:cambridge"
python3 -c "from gsplat.cuda._backend import _C" || return 1
