#!/bin/sh
# Install a Vulkan device for the GPU-path tests (tests/test_vulkan.py) when none is present.
# On a machine without a GPU, Mesa's lavapipe (package mesa-vulkan-drivers) is a software
# Vulkan device with shaderFloat64 and shaderInt64 that Taichi 1.7.4 runs on; with a GPU
# and its Vulkan driver installed this finds that and installs nothing.
set -eu

have_device() {
    # the Vulkan loader and at least one driver manifest (ICD)
    ldconfig -p 2>/dev/null | grep -q "libvulkan.so.1" || return 1
    for dir in /usr/share/vulkan/icd.d /etc/vulkan/icd.d /usr/local/share/vulkan/icd.d; do
        if ls "$dir"/*.json >/dev/null 2>&1; then
            return 0
        fi
    done
    return 1
}

if have_device; then
    echo "install-vulkan: found a Vulkan loader and driver"
    exit 0
fi

if ! command -v apt-get >/dev/null 2>&1; then
    echo "install-vulkan: no Vulkan driver and no apt-get; install Mesa's mesa-vulkan-drivers (lavapipe) by hand" >&2
    exit 1
fi

SUDO=""
if [ "$(id -u)" != "0" ]; then
    SUDO="sudo"
fi

export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends mesa-vulkan-drivers libvulkan1

if have_device; then
    echo "install-vulkan: installed lavapipe (mesa-vulkan-drivers)"
else
    echo "install-vulkan: installation finished but no Vulkan driver manifest was found" >&2
    exit 1
fi
