#!/usr/bin/env bash
# The prepared check for a real GPU, in two stages (the device machine has no Rust):
#
#   bash tools/device_check.sh build        # here: stripped release odgpu and test binaries into .device/
#   bash tools/device_check.sh run [DIR]    # there: info, odgpu tune (vits 518) and vits 518
#                                           # untuned and tuned, bench kernels, bench infer 518 and
#                                           # 1036, and the GPU tests, on each kernel family; logs
#                                           # and the tuning file to DIR
#
# `run` needs the Vulkan loader where the machine has none: carry .gl/ (see the device README)
# and it is unpacked first. The test binary was built here, so the paths cargo baked into it
# (the odgpu binary, the fixtures) are recreated there as links to this checkout.
set -uo pipefail
cd "$(dirname "$0")/.."
stage="${1:-}"
case "$stage" in
build)
    set -e
    cargo build --release
    test_bin=$(cargo test --release --test kernels --no-run --message-format=json 2>/dev/null |
        python3 -c 'import json,sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m["target"]["name"] == "kernels" and m.get("executable"):
        print(m["executable"])')
    mkdir -p .device
    strip -o .device/odgpu target/release/odgpu
    strip -o .device/kernels "$test_bin"
    # Where the test binary looks for the CLI and the checkout.
    echo "$PWD/target/release/odgpu" >.device/bin_path
    echo "$PWD" >.device/manifest_dir
    grep -qxF "/.device/" .git/info/exclude 2>/dev/null || echo "/.device/" >>.git/info/exclude
    ls -la .device
    echo "carry .device (and .gl for the Vulkan loader) and run: bash tools/device_check.sh run \$OUT"
    ;;
run)
    out="${2:-device_check_out}"
    mkdir -p "$out"
    if [ -d .gl ] && ! ldconfig -p | grep -q libvulkan; then
        for f in .gl/*.deb; do dpkg -x "$f" /; done
        ldconfig
    fi
    if [ -z "${VK_DRIVER_FILES:-}" ] && [ -f /usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json ]; then
        export VK_DRIVER_FILES=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
    fi
    manifest=$(cat .device/manifest_dir)
    if [ "$manifest" != "$PWD" ] && [ ! -e "$manifest" ]; then
        mkdir -p "$(dirname "$manifest")"
        ln -s "$PWD" "$manifest"
    fi
    bin_path=$(cat .device/bin_path)
    mkdir -p "$(dirname "$bin_path")"
    [ -e "$bin_path" ] || cp .device/odgpu "$bin_path"
    odgpu=.device/odgpu
    {
        echo "== nvidia-smi"
        nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv 2>&1 || true
        echo "== odgpu info"
        $odgpu info 2>&1
    } | tee "$out/info.log"
    # The tuning file lands in $out/cache, so it comes back with the logs.
    export XDG_CACHE_HOME="$PWD/$out/cache"
    for family in auto portable; do
        {
            echo "== ODGPU_KERNELS=$family: odgpu tune (vits 518, inference), then vits 518 untuned and tuned"
            ODGPU_KERNELS=$family timeout 200 $odgpu tune --preset vits --size 518 --budget-s 150 2>&1
            ODGPU_KERNELS=$family ODGPU_TUNE=off timeout 120 $odgpu bench infer --size 518 --reps 5 2>&1 | grep -E "total|peak"
            ODGPU_KERNELS=$family timeout 120 $odgpu bench infer --size 518 --reps 5 2>&1 | grep -E "total|peak"
        } | tee "$out/tune_$family.log"
    done
    for family in auto portable; do
        {
            echo "== ODGPU_KERNELS=$family: bench kernels"
            ODGPU_KERNELS=$family timeout 240 $odgpu bench kernels --reps 5 2>&1
            for size in 518 1036; do
                echo "== ODGPU_KERNELS=$family: bench infer --size $size"
                ODGPU_KERNELS=$family timeout 240 $odgpu bench infer --size "$size" --reps 5 2>&1
            done
            echo "== ODGPU_KERNELS=$family: bench train (vits 518, frozen encoder)"
            ODGPU_KERNELS=$family timeout 240 $odgpu bench train --preset vits --crop 518x518 --micro-batch 1 2>&1
        } | tee "$out/bench_$family.log"
    done
    # The GPU tests on each family (the CLI tests run the carried binary through the baked path).
    for family in auto portable; do
        echo "== ODGPU_KERNELS=$family: kernel and model tests"
        CI=true ODGPU_KERNELS=$family timeout 400 .device/kernels --test-threads 4 2>&1 | tail -40
    done | tee "$out/tests.log"
    ;;
*)
    echo "usage: bash tools/device_check.sh build | run [DIR]" >&2
    exit 2
    ;;
esac
