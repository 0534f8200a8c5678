"""The one owner of the OpenGL context (EGL, moderngl) and of every GPU resource.

Design note: `GpuContext` creates a headless EGL context (Mesa llvmpipe on the CPU
by default, any EGL driver such as NVIDIA's with the same code), compiles programs
from `shaders/` with a real `#include` (errors name the file and line), caches them
by (name, defines), and tracks every buffer/texture/framebuffer it hands out so that
`release()` frees them in reverse order. It is a context manager. It must be created
and used on one thread (moderngl#623); the service's worker process owns one.
"""

from __future__ import annotations

import contextlib
import os
import re
from collections.abc import Iterator
from importlib import resources
from pathlib import Path
from typing import cast

import moderngl

SHADER_ROOT = Path(str(resources.files("shaders")))
_INCLUDE = re.compile(r'^\s*#include\s+"([^"]+)"\s*$')
_MAX_INCLUDE_DEPTH = 8
# GL_CLIP_DISTANCE0: moderngl names no clip-distance capability, so this is the one raw GL enum
GL_CLIP_DISTANCE0 = 0x3000


class ShaderError(RuntimeError):
    """A shader failed to preprocess, compile or link; the message names file and line."""


def preprocess(name: str, defines: dict[str, object] | None = None,
               require_used: bool = True) -> tuple[str, list[str]]:
    """Expand `#include "file"` (relative to shaders/) and insert `#define`s after `#version`.

    Returns (source, files): `#line L F` directives number each file by its index in
    `files`, so a compiler message "F:L" maps back to files[F], line L. A define that no code
    of the expanded files names (a misspelt one: GLSL would ignore it) is a ShaderError, unless
    `require_used` is False (the caller checks the stages of a program together).
    """
    files: list[str] = []

    def expand(rel: str, stack: tuple[str, ...]) -> list[str]:
        if rel in stack:
            raise ShaderError(f"circular #include: {' -> '.join(stack + (rel,))}")
        if len(stack) >= _MAX_INCLUDE_DEPTH:
            raise ShaderError(f"#include nested deeper than {_MAX_INCLUDE_DEPTH}: {rel}")
        path = SHADER_ROOT / rel
        if not path.is_file():
            where = f" (included from {stack[-1]})" if stack else ""
            raise ShaderError(f"shader file not found: {rel}{where}")
        index = len(files)
        files.append(rel)
        out: list[str] = []
        for lineno, line in enumerate(path.read_text().splitlines(), start=1):
            m = _INCLUDE.match(line)
            if m:
                out.extend(expand(m.group(1), stack + (rel,)))
                out.append(f"#line {lineno + 1} {index}")
            elif line.startswith("#version"):
                out.append(line)
                for key, value in (defines or {}).items():
                    if not re.fullmatch(r"[A-Z_][A-Z0-9_]*", key):
                        raise ShaderError(f"bad define name {key!r}")
                    out.append(f"#define {key} {value}")
                out.append(f"#line {lineno + 1} {index}")
            else:
                out.append(line)
        if index > 0 or not out or not out[0].startswith("#version"):
            out.insert(0, f"#line 1 {index}")
        return out

    lines = expand(name, ())
    if require_used:
        check_defines_used(defines or {}, files, name)
    # #version must be the first line of the whole source
    version = [i for i, line in enumerate(lines) if line.startswith("#version")]
    if version and version[0] != 0:
        lines.insert(0, lines.pop(version[0]))
    return "\n".join(lines) + "\n", files


_COMMENTS = re.compile(r"//[^\n]*|/\*.*?\*/", re.S)
_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def shader_identifiers(files: list[str]) -> set[str]:
    """Every identifier in the code (comments left out) of these files under shaders/."""
    names: set[str] = set()
    for rel in files:
        names.update(_IDENTIFIER.findall(_COMMENTS.sub(" ", (SHADER_ROOT / rel).read_text())))
    return names


def check_defines_used(defines: dict[str, object], files: list[str], what: str) -> None:
    """ShaderError naming every define that the code of `files` never names (misspelt)."""
    unused = sorted(set(defines) - shader_identifiers(files))
    if unused:
        raise ShaderError(f"{what}: #define {', '.join(unused)} is never used by the shader source "
                          f"({', '.join(files)}): misspelt?")


def _rename_error(message: str, files: list[str]) -> str:
    """Turn Mesa's 'F:L(C): error' into 'file.glsl:L(C): error'."""
    def sub(m: re.Match) -> str:
        f = int(m.group(1))
        return f"{files[f] if f < len(files) else f}:{m.group(2)}"
    return re.sub(r"\b(\d+):(\d+)\(", lambda m: sub(m) + "(", message)


def uniform(program: moderngl.Program | moderngl.ComputeShader, name: str) -> moderngl.Uniform:
    """`program[name]` as the plain uniform it is (for `.write(bytes)`; set values by `program[name] = v`)."""
    return cast(moderngl.Uniform, program[name])


class GpuContext:
    """Headless GL 4.5 context; every GPU object of a bake is made and released here."""

    def __init__(self, backend: str | None = None) -> None:
        backend = backend or os.environ.get("PROBEBAKE_GL_BACKEND", "egl")
        try:
            self.ctx = moderngl.create_context(
                standalone=True, backend=backend, require=450)  # type: ignore[arg-type]  # stub: **settings: dict
        except Exception as exc:  # no EGL / no GL 4.5: say what to install
            raise RuntimeError(
                f"could not create a headless OpenGL 4.5 context through {backend}: {exc}. "
                "Install Mesa's EGL (apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri)."
            ) from exc
        self.ctx.gc_mode = None  # type: ignore[assignment]  # None (manual release) is valid; the stub says str
        self._programs: dict[tuple, moderngl.Program | moderngl.ComputeShader] = {}
        self._resources: list = []
        self._timer_query: moderngl.Query | None = None
        # GL name 0 (nothing to release): bound before framebuffers are released, since moderngl
        # rebinds the framebuffer it last used (after a texture read, for one), and binding a
        # deleted name is GL_INVALID_OPERATION
        self._default_framebuffer = self.ctx.detect_framebuffer(0)
        self.renderer = self.ctx.info.get("GL_RENDERER", "unknown")
        name = self.renderer.lower()
        # Mesa's CPU rasterisers: rays on the CPU and ray-traced capture pay there
        self.software = "llvmpipe" in name or "softpipe" in name or "swrast" in name

    def make_current(self) -> None:
        """Make this context current on the calling thread again (another GpuContext made and
        released on the same thread, as a nested bake does, leaves none current)."""
        self.ctx.__enter__()

    # -- programs ---------------------------------------------------------------------------
    def compute(self, name: str, **defines: object) -> moderngl.ComputeShader:
        """A compute program from shaders/NAME, cached by (name, defines)."""
        key = ("compute", name, tuple(sorted(defines.items())))
        if key not in self._programs:
            source, files = preprocess(name, defines)
            try:
                self._programs[key] = self.ctx.compute_shader(source)
            except moderngl.Error as exc:
                raise ShaderError(f"{name}: {_rename_error(str(exc), files)}") from None
        return cast(moderngl.ComputeShader, self._programs[key])  # keys starting 'compute'

    def program(self, vertex: str, fragment: str, **defines: object) -> moderngl.Program:
        """A render program from two files under shaders/, cached by (names, defines)."""
        key = ("render", vertex, fragment, tuple(sorted(defines.items())))
        if key not in self._programs:
            vs, vfiles = preprocess(vertex, defines, require_used=False)
            fs, ffiles = preprocess(fragment, defines, require_used=False)
            check_defines_used(defines, vfiles + ffiles, f"{vertex}+{fragment}")
            try:
                self._programs[key] = self.ctx.program(vertex_shader=vs, fragment_shader=fs)
            except moderngl.Error as exc:
                msg = str(exc)
                files = ffiles if "fragment" in msg.lower() else vfiles
                raise ShaderError(f"{vertex}+{fragment}: {_rename_error(msg, files)}") from None
        return cast(moderngl.Program, self._programs[key])  # keys starting 'render'

    # -- resources ----------------------------------------------------------------------------
    def track(self, obj):
        """Register a GPU object for release (returns it)."""
        self._resources.append(obj)
        return obj

    def buffer(self, data=None, reserve: int = 0) -> moderngl.Buffer:
        if data is not None:
            return self.track(self.ctx.buffer(memoryview(data).cast("B") if not isinstance(data, bytes)
                                              else data))
        return self.track(self.ctx.buffer(reserve=max(int(reserve), 4)))

    def texture(self, size: tuple[int, int], components: int, dtype: str = "f1") -> moderngl.Texture:
        """An uninitialised 2D texture (width, height) with 1..4 components of `dtype`."""
        return self.track(self.ctx.texture(size, components, dtype=dtype))

    def depth_texture(self, size: tuple[int, int]) -> moderngl.Texture:
        return self.track(self.ctx.depth_texture(size))

    def framebuffer(self, color_attachments=(), depth_attachment=None) -> moderngl.Framebuffer:
        return self.track(self.ctx.framebuffer(color_attachments=list(color_attachments),
                                               depth_attachment=depth_attachment))

    def vertex_array(self, program, content=()) -> moderngl.VertexArray:
        """A VAO of `program` over `content`: [(buffer, format, *attribute names)], may be empty."""
        return self.track(self.ctx.vertex_array(program, list(content)))

    def timer_query(self) -> moderngl.Query:
        """The context's one GL_TIME_ELAPSED query, reused by every timed pass: moderngl 5.x
        queries have no release(), so a query made per pass would live until the context ends;
        this one is freed with the context."""
        if self._timer_query is None:
            self._timer_query = self.ctx.query(time=True)
        return self._timer_query

    def resources(self) -> GpuResources:
        """A new group of GPU objects made through this context and released together."""
        return GpuResources(self)

    def _unbind_before_release(self, objs) -> None:
        if any(isinstance(obj, moderngl.Framebuffer) for obj in objs):
            self._default_framebuffer.use()

    def free(self, *objs) -> None:
        """Release objects before the context ends (e.g. per batch)."""
        self._unbind_before_release(objs)
        for obj in objs:
            if obj is None:
                continue
            obj.release()
            try:
                self._resources.remove(obj)
            except ValueError:
                pass

    @contextlib.contextmanager
    def clip_distances(self, count: int) -> Iterator[None]:
        """Enable gl_ClipDistance[0..count) for the draws inside the block."""
        for i in range(count):
            self.ctx.enable_direct(GL_CLIP_DISTANCE0 + i)
        try:
            yield
        finally:
            for i in range(count):
                self.ctx.disable_direct(GL_CLIP_DISTANCE0 + i)

    def memory_barrier(self) -> None:
        """Make image / buffer writes of earlier compute passes visible to later passes."""
        self.ctx.memory_barrier()

    @contextlib.contextmanager
    def scope(self) -> Iterator[GpuContext]:
        """One pass or one bake on this context: every object made through the context inside
        the block is released, in reverse order, when it ends (programs stay cached), so one
        context serves many bakes and previews without growing."""
        self.make_current()
        before = {id(obj) for obj in self._resources}
        try:
            yield self
        finally:
            made = [obj for obj in self._resources if id(obj) not in before]
            self._resources = [obj for obj in self._resources if id(obj) in before]
            self._unbind_before_release(made)
            for obj in reversed(made):
                obj.release()

    def live_objects(self) -> int:
        """Objects made through this context and not yet released (programs not counted)."""
        return len(self._resources)

    def check_error(self) -> None:
        err = self.ctx.error
        if err != "GL_NO_ERROR":
            raise RuntimeError(f"OpenGL error: {err}")

    def release(self) -> None:
        """Free every tracked object in reverse order, the program cache, then the context."""
        for obj in reversed(self._resources):
            obj.release()
        self._resources.clear()
        for prog in self._programs.values():
            prog.release()
        self._programs.clear()
        self._timer_query = None
        self.ctx.release()

    def __enter__(self) -> GpuContext:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


class GpuResources:
    """GPU objects of one owner (a renderer's uploads, one frame's targets), made through a
    GpuContext, which tracks them too, and released together in reverse order of creation.
    A context manager."""

    def __init__(self, gpu: GpuContext) -> None:
        self.gpu = gpu
        self._objects: list = []

    def adopt(self, *objs):
        """Take over objects the context made for someone else (returns the last one)."""
        self._objects.extend(objs)
        return objs[-1] if objs else None

    def buffer(self, data=None, reserve: int = 0) -> moderngl.Buffer:
        return self.adopt(self.gpu.buffer(data, reserve))

    def texture(self, size: tuple[int, int], components: int, dtype: str = "f1") -> moderngl.Texture:
        return self.adopt(self.gpu.texture(size, components, dtype))

    def depth_texture(self, size: tuple[int, int]) -> moderngl.Texture:
        return self.adopt(self.gpu.depth_texture(size))

    def framebuffer(self, color_attachments=(), depth_attachment=None) -> moderngl.Framebuffer:
        return self.adopt(self.gpu.framebuffer(color_attachments, depth_attachment))

    def vertex_array(self, program, content=()) -> moderngl.VertexArray:
        return self.adopt(self.gpu.vertex_array(program, content))

    def release(self) -> None:
        self.gpu.free(*reversed(self._objects))
        self._objects.clear()

    def __enter__(self) -> GpuResources:
        return self

    def __exit__(self, *exc) -> None:
        self.release()
