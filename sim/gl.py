"""The one offscreen OpenGL context of the process (moderngl on EGL: Mesa llvmpipe here, no display).

Everything in `fringescan.sim` that draws (the renderer, board views, simulated devices) gets its
context from `context()`, so a process holds one.  The context is current on the thread that
created it: draw from that thread (or hold `LOCK` and call ``ctx.__enter__``).
"""
from __future__ import annotations

import threading

_CTX = None
LOCK = threading.RLock()


def context():
    """The shared moderngl context (created on first use, GL 4.3 or later)."""
    global _CTX
    with LOCK:
        if _CTX is None:
            import moderngl

            try:
                _CTX = moderngl.create_standalone_context(backend="egl", require=430)
            except Exception as exc:  # the cause is the platform, say so once, with the fix
                raise RuntimeError(
                    "cannot create an offscreen OpenGL 4.3 context through EGL "
                    f"({exc}); the simulator needs Mesa's EGL (libegl1, libgl1-mesa-dri)") from exc
            # release GL objects (framebuffers of hundreds of MB) when their Python objects go
            _CTX.gc_mode = "auto"
        return _CTX
