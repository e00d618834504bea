"""The projector as a fullscreen window: pyglet (default) or glfw, patterns drawn with moderngl.

Every pattern is uploaded once as a texture when the projector starts and drawn pixel for pixel
(``texelFetch`` at the window pixel: no filtering, no scaling), so what reaches the projector is
exactly ``fringescan.core.patterns.pattern_image``, gamma pre-compensated where an inverse
response is given. ``show()`` draws, swaps with vsync and returns a `DisplayEvent` with the frame
counter and the host time right after the swap.

Headless: ``headless=True`` uses pyglet's EGL headless display (a fake 1920x1080 screen); glfw
needs an X display (its null platform works only with OSMesa, where moderngl finds no GL).
Otherwise the window opens on the X display in ``DISPLAY`` (a real one, or Xvfb).
"""
from __future__ import annotations

import time

import numpy as np

from fringescan.core.patterns import pattern_image

from .base import DeviceError, DeviceTimeout, DisplayEvent, Lifecycle, PATTERN_NAMES

BACKENDS = ("pyglet", "glfw")

_VERTEX = """
#version 330
in vec2 in_pos;
void main() { gl_Position = vec4(in_pos, 0.0, 1.0); }
"""
_FRAGMENT = """
#version 330
uniform usampler2D pattern;
uniform int height;
out vec4 colour;
void main() {
    // Window row 0 is at the bottom in GL, image row 0 at the top.
    ivec2 p = ivec2(int(gl_FragCoord.x), height - 1 - int(gl_FragCoord.y));
    float v = float(texelFetch(pattern, p, 0).r) / 255.0;
    colour = vec4(v, v, v, 1.0);
}
"""


def list_monitors(backend: str = "pyglet", *, headless: bool = False) -> list[str]:
    """Describe the monitors a backend sees: ``["0: NAME 1920x1080+0+0", ...]``."""
    if backend == "pyglet":
        pyglet = _import_pyglet(headless)
        screens = pyglet.display.get_display().get_screens()
        return [f"{i}: {_screen_name(s)} {s.width}x{s.height}+{s.x}+{s.y}" for i, s in enumerate(screens)]
    if backend == "glfw":
        glfw = _init_glfw(headless)
        out = []
        for i, m in enumerate(glfw.get_monitors() or []):
            mode = glfw.get_video_mode(m)
            x, y = glfw.get_monitor_pos(m)
            name = glfw.get_monitor_name(m)
            name = name.decode(errors="replace") if isinstance(name, bytes) else str(name)
            out.append(f"{i}: {name} {mode.size.width}x{mode.size.height}+{x}+{y}")
        return out
    raise ValueError(f"projector backend must be one of {BACKENDS}, got {backend!r}")


def _screen_name(screen) -> str:
    for attr in ("get_monitor_name", "name"):
        v = getattr(screen, attr, None)
        try:
            v = v() if callable(v) else v
        except Exception:
            v = None
        if v:
            return str(v)
    return "screen"


def _import_pyglet(headless: bool):
    import pyglet

    if headless:
        pyglet.options["headless"] = True
    # pyglet's GL error checks trip over moderngl sharing the context (GLException 0x1282 on close).
    pyglet.options["debug_gl"] = False
    return pyglet


_GLFW_READY = False


def _init_glfw(headless: bool):
    global _GLFW_READY
    import glfw

    if headless:
        # glfw's null platform needs OSMesa, and moderngl finds no GL loader there: use pyglet.
        raise DeviceError("the glfw projector needs an X display; use backend 'pyglet' for headless")
    if not _GLFW_READY:
        if not glfw.init():
            raise DeviceError("glfw could not initialise (no X display? set DISPLAY or use headless=True)")
        _GLFW_READY = True
    return glfw


class WindowProjector(Lifecycle):
    """A projector driven as a fullscreen window.

    Parameters
    ----------
    backend : "pyglet" or "glfw".
    monitor : index into `list_monitors`, or a substring of the monitor's name.
    period_px : fringe period in projector pixels.  phase0_rad : phase at column 0.
    inverse_response : optional (256,) uint8 LUT pre-compensating the projector's gamma.
    headless : use an offscreen display (CI, tests).
    """

    def __init__(self, *, backend: str = "pyglet", monitor: int | str = 0, period_px: float = 16.0,
                 phase0_rad: float = 0.0, inverse_response: np.ndarray | None = None,
                 headless: bool = False, vsync: bool = True) -> None:
        super().__init__()
        if backend not in BACKENDS:
            raise ValueError(f"projector backend must be one of {BACKENDS}, got {backend!r}")
        if period_px <= 0:
            raise ValueError(f"period_px must be > 0, got {period_px}")
        if inverse_response is not None:
            inverse_response = np.asarray(inverse_response)
            if inverse_response.shape != (256,):
                raise ValueError(f"inverse_response must be a (256,) LUT, got {inverse_response.shape}")
            inverse_response = inverse_response.astype(np.uint8)
        self._name = f"projector ({backend}, monitor {monitor})"
        self.backend, self.monitor, self.headless, self.vsync = backend, monitor, headless, vsync
        self.period_px, self.phase0_rad, self.inverse_response = period_px, phase0_rad, inverse_response
        self._size: tuple[int, int] | None = None
        self._frame = 0
        self._current: str | None = None
        self._window = None
        self._ctx = None
        self._textures: dict[str, object] = {}

    # -- capabilities
    @property
    def size(self) -> tuple[int, int]:
        if self._size is None:
            raise DeviceError(f"{self._name}: size is known once started")
        return self._size

    @property
    def frame(self) -> int:
        return self._frame

    @property
    def current_pattern(self) -> str | None:
        return self._current

    supports_display_timestamps = property(lambda self: True)

    # -- lifecycle
    def start(self) -> None:
        self._begin_start()
        try:
            if self.backend == "pyglet":
                self._open_pyglet()
            else:
                self._open_glfw()
            self._setup_gl()
        except BaseException:
            self._release()
            self._end_start()
            raise

    def _pick(self, names: list[str]) -> int:
        m = self.monitor
        if isinstance(m, int) or (isinstance(m, str) and m.isdigit()):
            idx = int(m)
            if 0 <= idx < len(names):
                return idx
        else:
            hits = [i for i, n in enumerate(names) if str(m).lower() in n.lower()]
            if hits:
                return hits[0]
        raise DeviceError(f"projector: no monitor {m!r}; monitors: " + ("; ".join(names) or "none"))

    def _open_pyglet(self) -> None:
        pyglet = _import_pyglet(self.headless)
        display = pyglet.display.get_display()
        screens = display.get_screens()
        idx = self._pick(list_monitors("pyglet", headless=self.headless))
        screen = screens[idx]
        # Ask for 8 bits a channel: a default config may be RGB565, which quantises the fringes.
        config = pyglet.gl.Config(double_buffer=True, major_version=3, minor_version=3,
                                  red_size=8, green_size=8, blue_size=8)
        try:
            self._window = pyglet.window.Window(fullscreen=True, screen=screen, vsync=self.vsync,
                                                config=config, caption="fringescan projector")
        except pyglet.window.NoSuchConfigException:
            self._window = pyglet.window.Window(fullscreen=True, screen=screen, vsync=self.vsync,
                                                caption="fringescan projector")
        self._window.set_mouse_visible(False)
        self._window.switch_to()
        self._size = (screen.width, screen.height)

    def _open_glfw(self) -> None:
        glfw = _init_glfw(self.headless)
        names = list_monitors("glfw", headless=self.headless)
        monitors = glfw.get_monitors() or []
        idx = self._pick(names)
        monitor = monitors[idx]
        mode = glfw.get_video_mode(monitor)
        glfw.window_hint(glfw.CONTEXT_VERSION_MAJOR, 3)
        glfw.window_hint(glfw.CONTEXT_VERSION_MINOR, 3)
        glfw.window_hint(glfw.OPENGL_PROFILE, glfw.OPENGL_CORE_PROFILE)
        window = glfw.create_window(mode.size.width, mode.size.height, "fringescan projector", monitor, None)
        if not window:
            raise DeviceError(f"projector: glfw could not open a fullscreen window on {names[idx]}")
        self._window = window
        glfw.make_context_current(window)
        glfw.swap_interval(1 if self.vsync else 0)
        self._size = tuple(int(v) for v in glfw.get_framebuffer_size(window))

    def _setup_gl(self) -> None:
        import moderngl

        # Wrap the window's current context (EGL or GLX, whichever is current). moderngl's
        # create_context() does this only while no other context was made in the process (the
        # simulator's makes one); init_context always does, and it needs no GLX when headless.
        moderngl.init_context()
        self._ctx = ctx = moderngl.get_context()
        if ctx.version_code < 330:
            raise DeviceError(f"{self._name}: OpenGL 3.3 needed, the window has {ctx.version_code}")
        w, h = self._size
        self._prog = ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
        self._prog["height"].value = h
        quad = np.array([-1, -1, 1, -1, -1, 1, 1, 1], dtype="f4")
        self._vbo = ctx.buffer(quad.tobytes())
        self._vao = ctx.vertex_array(self._prog, [(self._vbo, "2f", "in_pos")])
        for name in PATTERN_NAMES:
            img = pattern_image(name, (w, h), self.period_px, self.phase0_rad, self.inverse_response)
            self.load(name, img)

    def load(self, name: str, image: np.ndarray) -> None:
        """Upload an extra pattern (e.g. a grey level for response measurement): (H, W) uint8."""
        self._require_started("load()")
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.shape != (self._size[1], self._size[0]):
            raise ValueError(f"pattern {name!r} must be ({self._size[1]}, {self._size[0]}) uint8, "
                             f"got {image.shape} {image.dtype}")
        old = self._textures.pop(name, None)
        if old is not None:
            old.release()
        self._make_current()
        tex = self._ctx.texture(self._size, 1, np.ascontiguousarray(image).tobytes(), dtype="u1")
        tex.filter = (self._ctx.NEAREST, self._ctx.NEAREST)
        self._textures[name] = tex

    def _make_current(self) -> None:
        if self.backend == "pyglet":
            self._window.switch_to()
        else:
            import glfw

            glfw.make_context_current(self._window)

    def show(self, pattern: str, *, timeout_s: float = 1.0) -> DisplayEvent:
        self._require_started("show()")
        if pattern not in self._textures:
            raise ValueError(f"unknown pattern {pattern!r}; loaded: {', '.join(self._textures)}")
        t0 = time.monotonic()
        self._make_current()
        self._draw(pattern)
        if self.backend == "pyglet":
            self._window.dispatch_events()
            self._window.flip()
        else:
            import glfw

            glfw.swap_buffers(self._window)
            glfw.poll_events()
        self._ctx.finish()
        stamp = time.monotonic_ns()
        if time.monotonic() - t0 > timeout_s:
            raise DeviceTimeout(f"{self._name}: showing {pattern!r} took longer than {timeout_s} s")
        self._frame += 1
        self._current = pattern
        return DisplayEvent(self._frame, stamp, pattern)

    def _draw(self, pattern: str) -> None:
        ctx = self._ctx
        ctx.screen.use()
        ctx.viewport = (0, 0, *self._size)
        self._textures[pattern].use(0)
        self._prog["pattern"].value = 0
        self._vao.render(mode=ctx.TRIANGLE_STRIP)

    def white(self, *, timeout_s: float = 1.0) -> DisplayEvent:
        return self.show("white", timeout_s=timeout_s)

    def black(self, *, timeout_s: float = 1.0) -> DisplayEvent:
        return self.show("black", timeout_s=timeout_s)

    def read_back(self, pattern: str | None = None) -> np.ndarray:
        """What the window draws for ``pattern`` (default: the current one), read from the
        framebuffer: (H, W) uint8, image row 0 at the top."""
        self._require_started("read_back()")
        pattern = pattern or self._current
        if pattern is None:
            raise DeviceError(f"{self._name}: nothing shown yet")
        self._make_current()
        self._draw(pattern)
        self._ctx.finish()
        w, h = self._size
        data = np.frombuffer(self._ctx.screen.read(viewport=(0, 0, w, h), components=3), np.uint8)
        return np.ascontiguousarray(data.reshape(h, w, 3)[::-1, :, 0])

    def close(self) -> None:
        if not self._begin_close():
            return
        self._release()

    def _release(self) -> None:
        for tex in self._textures.values():
            tex.release()
        self._textures.clear()
        if self._ctx is not None:
            for attr in ("_vao", "_vbo", "_prog"):
                obj = getattr(self, attr, None)
                if obj is not None:
                    obj.release()
            _ = self._ctx.error  # clear a pending GL error before the window goes
            self._ctx = None
        if self._window is not None:
            if self.backend == "pyglet":
                self._window.close()
            else:
                import glfw

                glfw.destroy_window(self._window)
            self._window = None
