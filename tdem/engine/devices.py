"""The name of the device that runs the kernels, for summary.json (no Taichi).

Taichi does not report which device it opened, so this asks the drivers
directly through ctypes: the CPU model from /proc/cpuinfo, the first CUDA
device (Taichi's default) from libcuda, and for Vulkan the physical device
Taichi picks: ``TI_VISIBLE_DEVICE`` when set, otherwise the best device type
(discrete, integrated, virtual GPU, then CPU; lavapipe is a CPU device).
Any failure gives a plain description rather than an error: the name is
informative, never needed to run.
"""
from __future__ import annotations

import ctypes
import os
import platform

# VkPhysicalDeviceType: 1 integrated, 2 discrete, 3 virtual, 4 cpu
_TYPE_RANK = {2: 4, 1: 3, 3: 2, 4: 1}
_TYPE_NAME = {0: "other", 1: "integrated GPU", 2: "discrete GPU", 3: "virtual GPU", 4: "CPU"}


def describe(backend: str) -> str:
    try:
        if backend == "cuda":
            return _cuda_name()
        if backend == "vulkan":
            return _vulkan_name()
    except Exception as exc:  # an unusual driver: say so instead of failing a finished run
        return f"{backend} device (name not read: {exc})"
    return _cpu_name()


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return f"{line.split(':', 1)[1].strip()} ({os.cpu_count()} threads)"
    except OSError:
        pass
    return f"{platform.processor() or platform.machine()} ({os.cpu_count()} threads)"


def _cuda_name() -> str:
    cuda = ctypes.CDLL("libcuda.so.1")
    dev = ctypes.c_int()
    name = ctypes.create_string_buffer(256)
    if cuda.cuInit(0) != 0 or cuda.cuDeviceGet(ctypes.byref(dev), 0) != 0:
        raise RuntimeError("cuInit/cuDeviceGet failed")
    cuda.cuDeviceGetName(name, 256, dev)
    return name.value.decode(errors="replace")


class _AppInfo(ctypes.Structure):
    _fields_ = [("sType", ctypes.c_uint32), ("pNext", ctypes.c_void_p), ("pApplicationName", ctypes.c_char_p),
                ("applicationVersion", ctypes.c_uint32), ("pEngineName", ctypes.c_char_p),
                ("engineVersion", ctypes.c_uint32), ("apiVersion", ctypes.c_uint32)]


class _InstanceInfo(ctypes.Structure):
    _fields_ = [("sType", ctypes.c_uint32), ("pNext", ctypes.c_void_p), ("flags", ctypes.c_uint32),
                ("pApplicationInfo", ctypes.POINTER(_AppInfo)), ("enabledLayerCount", ctypes.c_uint32),
                ("ppEnabledLayerNames", ctypes.c_void_p), ("enabledExtensionCount", ctypes.c_uint32),
                ("ppEnabledExtensionNames", ctypes.c_void_p)]


def vulkan_devices() -> list:
    """[(name, device type code, api version string)] of every Vulkan physical device."""
    vk = ctypes.CDLL("libvulkan.so.1")
    app = _AppInfo(0, None, b"tdem", 1, b"tdem", 1, (1 << 22) | (1 << 12))   # VK_API_VERSION_1_1
    info = _InstanceInfo(1, None, 0, ctypes.pointer(app), 0, None, 0, None)
    inst = ctypes.c_void_p()
    if vk.vkCreateInstance(ctypes.byref(info), None, ctypes.byref(inst)) != 0:
        raise RuntimeError("vkCreateInstance failed")
    try:
        count = ctypes.c_uint32(0)
        vk.vkEnumeratePhysicalDevices(inst, ctypes.byref(count), None)
        handles = (ctypes.c_void_p * count.value)()
        vk.vkEnumeratePhysicalDevices(inst, ctypes.byref(count), handles)
        out = []
        for h in handles[: count.value]:
            # VkPhysicalDeviceProperties starts with apiVersion, driverVersion, vendorID, deviceID,
            # deviceType (4 bytes each), then deviceName[256]; the limits that follow are not read,
            # the buffer only has to be larger than the whole struct (~830 bytes)
            buf = ctypes.create_string_buffer(4096)
            vk.vkGetPhysicalDeviceProperties(ctypes.c_void_p(h), buf)
            api = int.from_bytes(buf.raw[0:4], "little")
            dtype = int.from_bytes(buf.raw[16:20], "little")
            name = buf.raw[20:276].split(b"\0", 1)[0].decode(errors="replace")
            out.append((name, dtype, f"{(api >> 22) & 0x7F}.{(api >> 12) & 0x3FF}"))
        return out
    finally:
        vk.vkDestroyInstance(inst, None)


def _vulkan_name() -> str:
    devs = vulkan_devices()
    if not devs:
        raise RuntimeError("no Vulkan physical device")
    pick = os.environ.get("TI_VISIBLE_DEVICE")
    if pick is not None and pick.strip().isdigit() and int(pick) < len(devs):
        name, dtype, api = devs[int(pick)]
    else:
        name, dtype, api = max(devs, key=lambda d: _TYPE_RANK.get(d[1], 0))
    return f"{name} (Vulkan {api}, {_TYPE_NAME.get(dtype, 'other')})"
