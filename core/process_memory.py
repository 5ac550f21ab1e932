"""The process's peak resident memory, on every platform the manifest names.

``resource.getrusage`` exists only on Unix, and its ``ru_maxrss`` is in KiB on Linux but in
bytes on macOS; Windows reports the same figure as ``PeakWorkingSetSize`` of
``GetProcessMemoryInfo`` (psapi), reached through ctypes. Where none of these is available the
peak is unknown (``None``), never a guess.
"""

import sys

try:
    import resource
except ImportError:                     # Windows (and any platform without it)
    resource = None


def peak_resident_mb():
    """Peak resident set size of this process so far, in MiB (float), or None if unknown."""
    if resource is not None:
        try:
            rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        except (OSError, ValueError):
            return None
        # macOS reports bytes, Linux and the BSDs KiB
        return rss / (1024.0 * 1024.0) if sys.platform == "darwin" else rss / 1024.0
    if sys.platform == "win32":
        return _windows_peak_working_set_mb()
    return None


def _windows_peak_working_set_mb():
    import ctypes
    from ctypes import wintypes

    class ProcessMemoryCounters(ctypes.Structure):
        _fields_ = [("cb", wintypes.DWORD), ("PageFaultCount", wintypes.DWORD),
                    ("PeakWorkingSetSize", ctypes.c_size_t), ("WorkingSetSize", ctypes.c_size_t),
                    ("QuotaPeakPagedPoolUsage", ctypes.c_size_t),
                    ("QuotaPagedPoolUsage", ctypes.c_size_t),
                    ("QuotaPeakNonPagedPoolUsage", ctypes.c_size_t),
                    ("QuotaNonPagedPoolUsage", ctypes.c_size_t),
                    ("PagefileUsage", ctypes.c_size_t), ("PeakPagefileUsage", ctypes.c_size_t)]

    try:
        counters = ProcessMemoryCounters()
        counters.cb = ctypes.sizeof(counters)
        kernel32 = ctypes.WinDLL("kernel32")
        psapi = ctypes.WinDLL("psapi")
        kernel32.GetCurrentProcess.restype = wintypes.HANDLE
        psapi.GetProcessMemoryInfo.argtypes = [wintypes.HANDLE,
                                               ctypes.POINTER(ProcessMemoryCounters),
                                               wintypes.DWORD]
        psapi.GetProcessMemoryInfo.restype = wintypes.BOOL
        if not psapi.GetProcessMemoryInfo(kernel32.GetCurrentProcess(), ctypes.byref(counters),
                                          counters.cb):
            return None
        return counters.PeakWorkingSetSize / (1024.0 * 1024.0)
    except (OSError, AttributeError):
        return None
