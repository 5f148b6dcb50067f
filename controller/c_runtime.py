"""Run the generated C actor in the controller process: build with ``cc``, load with ``ctypes``.

``ecoshift controller --runtime c`` uses :class:`CPolicy` in place of onnxruntime. Everything
around the actor stays: the same manifest check and metadata checks as
:class:`controller.policy.OnnxPolicy` (it is a subclass), the same supervisor, the same
metrics. On top, the library must declare the policy file's SHA-256
(``ecoshift_policy_sha256()``): a library built from another policy is refused.

Where the library comes from, in order of precedence:

* ``library=`` a prebuilt ``.so`` (built for an ECU image, say) — loaded and SHA-checked;
* ``source_dir=`` a directory written by ``ecoshift export --c`` — built;
* neither: the source is generated from the policy file into the cache and built.

Builds go to a cache directory keyed by the SHA-256 of source, header, compiler and flags
(``$ECOSHIFT_C_CACHE``, default ``<tmp>/ecoshift-c-cache``), never into the repository, and are
written atomically, so concurrent controllers share one build and a half-written library is
never loaded. The controller process needs a C compiler only when no prebuilt library is given;
the library itself needs nothing but libm.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import math
import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from controller import c_export
from controller.c_compiler import CompilerMissing, find_compiler
from controller.policy import GEAR_COMMANDS, OnnxPolicy, PolicyAction, PolicyError

SHARED_FLAGS = (*c_export.CFLAGS_CHECK, "-fPIC", "-shared")
"""The strict set plus a shared object: the portable build (what an ECU toolchain would get)."""
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_GEAR_CMDS = np.asarray(GEAR_COMMANDS, np.int8)


class BuildError(RuntimeError):
    """The compiler refused the source; the message carries its first lines of output."""


class _Dist(ctypes.Structure):
    _fields_ = [
        ("torque_mean", ctypes.c_float),
        ("torque_std", ctypes.c_float),
        ("gear_logits", ctypes.c_float * 3),
        ("gear_probs", ctypes.c_float * 3),
    ]


@functools.lru_cache(maxsize=4)
def _accepts(cc: str, flag: str) -> bool:
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "t.c"
        src.write_text("int ecoshift_probe(void) { return 0; }\n")
        res = subprocess.run(
            [cc, *c_export.CFLAGS_CHECK, flag, "-c", "-o", str(Path(tmp) / "t.o"), str(src)],
            capture_output=True,
            timeout=60,
        )
        return res.returncode == 0 and not res.stderr


def runtime_cflags(native: bool = True) -> tuple[str, ...]:
    """Flags of the controller's own build: the strict set, a shared object and, when the
    compiler takes it, ``-march=native`` — the library runs on the machine that builds it (AVX2/
    FMA halve the two 256x256 layers here). ``native=False`` is the portable build."""
    flags = SHARED_FLAGS
    if native and os.environ.get("ECOSHIFT_C_PORTABLE") != "1":
        try:
            cc = find_compiler()
        except CompilerMissing:
            return flags
        if _accepts(cc, "-march=native"):
            flags = (*flags, "-march=native")
    return flags


def cache_dir() -> Path:
    default = Path(tempfile.gettempdir()) / "ecoshift-c-cache"
    return Path(os.environ.get("ECOSHIFT_C_CACHE") or default)


def build_library(source_dir: str | Path, flags: tuple[str, ...] | None = None) -> Path:
    """Compile ``source_dir/ecoshift_policy.c`` into a cached shared library; returns its path.

    ``flags`` default to :func:`runtime_cflags`.

    Raises :class:`CompilerMissing` or :class:`BuildError` (with the compiler's message).
    """
    src_dir = Path(source_dir)
    src, hdr = src_dir / c_export.SOURCE_NAME, src_dir / c_export.HEADER_NAME
    for f in (src, hdr):
        if not f.is_file():
            raise BuildError(f"{f}: not found (write it with `ecoshift export --c {src_dir}`)")
    cc = find_compiler()
    flags = runtime_cflags() if flags is None else flags
    key = hashlib.sha256()
    for part in (src.read_bytes(), hdr.read_bytes(), cc.encode(), " ".join(flags).encode()):
        key.update(part)
        key.update(b"\0")
    out_dir = cache_dir() / key.hexdigest()[:24]
    lib = out_dir / "libecoshift_policy.so"
    if lib.is_file():
        return lib
    out_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="lib.", suffix=".so.tmp", dir=out_dir)
    os.close(fd)
    try:
        cmd = [cc, *flags, "-I", str(src_dir), "-o", tmp, str(src), "-lm"]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if res.returncode != 0:
            msg = "\n".join((res.stderr or res.stdout).strip().splitlines()[:20])
            raise BuildError(f"{src}: `{' '.join(cmd)}` failed:\n{msg}")
        if res.stderr.strip():  # -Werror makes warnings errors; anything else is worth seeing
            raise BuildError(f"{src}: compiler printed diagnostics:\n{res.stderr.strip()}")
        os.replace(tmp, lib)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return lib


class CActor:
    """The loaded library: one ``step`` per state, through ctypes with preallocated buffers."""

    def __init__(self, library: str | Path):
        self.path = Path(library)
        try:
            self._lib = ctypes.CDLL(str(self.path))
        except OSError as exc:
            raise PolicyError(f"{self.path}: cannot load the C policy library: {exc}") from exc
        lib = self._lib
        try:
            lib.ecoshift_policy_sha256.restype = ctypes.c_char_p
            lib.ecoshift_policy_sha256.argtypes = []
            lib.ecoshift_policy_abi_version.restype = ctypes.c_int
            lib.ecoshift_policy_abi_version.argtypes = []
            step = lib.ecoshift_policy_step
        except AttributeError as exc:
            raise PolicyError(f"{self.path}: not an ecoshift policy library: {exc}") from exc
        self.abi_version = int(lib.ecoshift_policy_abi_version())
        if self.abi_version != c_export.ABI_VERSION:
            raise PolicyError(
                f"{self.path}: ABI version {self.abi_version}, this controller calls "
                f"{c_export.ABI_VERSION}; re-export with `ecoshift export --c`"
            )
        self.sha256 = lib.ecoshift_policy_sha256().decode("ascii")
        self.obs = (ctypes.c_float * 4)()
        self.mask = (ctypes.c_uint8 * 3)()
        self.torque = ctypes.c_float()
        self.gear = ctypes.c_int8()
        self.dist = _Dist()
        step.restype = ctypes.c_int
        step.argtypes = [
            ctypes.POINTER(ctypes.c_float),
            ctypes.POINTER(ctypes.c_uint8),
            ctypes.POINTER(ctypes.c_float),
            ctypes.POINTER(ctypes.c_int8),
            ctypes.POINTER(_Dist),
        ]
        self._step = step
        self._args = (
            self.obs,
            self.mask,
            ctypes.byref(self.torque),
            ctypes.byref(self.gear),
            ctypes.byref(self.dist),
        )

    def step(self) -> int:
        """Run on the values in ``self.obs`` / ``self.mask``; results in torque/gear/dist."""
        return self._step(*self._args)

    def run_batch(self, obs: np.ndarray, mask: np.ndarray):
        """``(torque_nm, gear_cmd, mean, std, logits, probs, rc)`` for rows of obs/mask."""
        n = obs.shape[0]
        torque = np.empty(n, np.float32)
        gear = np.empty(n, np.int8)
        mean, std = np.empty(n, np.float32), np.empty(n, np.float32)
        logits, probs = np.empty((n, 3), np.float32), np.empty((n, 3), np.float32)
        rc = np.empty(n, np.int32)
        o, m, d = self.obs, self.mask, self.dist
        obs_rows, mask_rows = obs.tolist(), (np.asarray(mask) > 0.5).tolist()
        for k in range(n):
            o[0], o[1], o[2], o[3] = obs_rows[k]
            m[0], m[1], m[2] = mask_rows[k]
            rc[k] = self.step()
            torque[k], gear[k] = self.torque.value, self.gear.value
            mean[k], std[k] = d.torque_mean, d.torque_std
            logits[k] = d.gear_logits[:]
            probs[k] = d.gear_probs[:]
        return torque, gear, mean, std, logits, probs, rc


class CPolicy(OnnxPolicy):
    """A policy file whose actor runs as the generated C (see the module docstring).

    Same interface and outputs as :class:`OnnxPolicy`; an error code from the C (non-finite
    input or output) becomes NaN outputs, as onnxruntime would give, so the supervisor judges
    the proposal exactly as it judges onnxruntime's.
    """

    runtime = "c"

    def __init__(
        self,
        path: str | Path,
        explore: bool = False,
        seed: int = 0,
        *,
        library: str | Path | None = None,
        source_dir: str | Path | None = None,
        int8: bool = False,
    ):
        self._library_arg = library
        self._source_arg = source_dir
        self.int8 = int8
        super().__init__(path, explore=explore, seed=seed)

    def _open_runtime(self, model_bytes: bytes) -> None:
        try:
            if self._library_arg is not None:
                lib = Path(self._library_arg)
                if not lib.is_file():
                    raise PolicyError(f"{lib}: no such C policy library")
            else:
                src = self._source_arg
                if src is None:
                    src = cache_dir() / "src" / f"{self.sha256[:24]}{'-int8' if self.int8 else ''}"
                    if not (src / c_export.SOURCE_NAME).is_file():
                        c_export.export_c(self.path, src, int8=self.int8)
                elif c_export.header_sha256(Path(src) / c_export.HEADER_NAME) != self.sha256:
                    raise PolicyError(
                        f"{src}/{c_export.HEADER_NAME}: ECOSHIFT_POLICY_SHA256 is not the "
                        f"SHA-256 of {self.path} ({self.sha256[:16]}…); re-export"
                    )
                lib = build_library(src)
        except (CompilerMissing, BuildError, c_export.CExportError) as exc:
            raise PolicyError(f"{self.path}: C runtime: {exc}") from exc
        self.c = CActor(lib)
        if self.c.sha256 != self.sha256:
            raise PolicyError(
                f"{lib}: built from policy {self.c.sha256[:16]}…, not {self.path} "
                f"({self.sha256[:16]}…); refusing a library for another policy"
            )
        self.library = lib

    def _run(self, obs: np.ndarray, mask: np.ndarray):
        _t, _g, mean, std, logits, _p, rc = self.c.run_batch(obs, mask)
        bad = rc != 0
        if bad.any():
            mean[bad], std[bad], logits[bad] = np.nan, np.nan, np.nan
        return mean, std, logits

    def act_full(self, obs: np.ndarray, gear_mask: np.ndarray) -> PolicyAction:
        """One vehicle without exploration: the C's own action and distribution (no numpy
        softmax); otherwise the generic path of :class:`OnnxPolicy` on the C outputs."""
        if self.explore or obs.shape[0] != 1:
            return super().act_full(obs, gear_mask)
        c = self.c
        o, m = c.obs, c.mask
        o[0], o[1], o[2], o[3] = obs[0].tolist()
        mr = gear_mask[0].tolist()
        m[0], m[1], m[2] = mr[0] > 0.5, mr[1] > 0.5, mr[2] > 0.5
        rc = c.step()
        d = c.dist
        if rc:
            nan = math.nan
            mean = std = torque_nm = nan
            probs = [nan, nan, nan]
            gear = 0
            log_gear = nan
        else:
            # N m in double from the float32 mean, as OnnxPolicy does (the C's own float32
            # product differs by one float32 rounding, ~1e-7 relative)
            mean, std = d.torque_mean, d.torque_std
            torque_nm = mean * self.torque_scale_nm
            probs = d.gear_probs[:]
            gear = c.gear.value
            log_gear = math.log(max(probs[gear + 1], 1e-30))
        log_prob = -math.log(std) - _HALF_LOG_2PI + log_gear if std == std else math.nan
        a = np.array((mean, torque_nm, mean, std, log_prob, log_gear))
        return PolicyAction(
            torque_norm=a[0:1],
            wheel_torque_nm=a[1:2],
            gear_cmd=_GEAR_CMDS[gear + 1 : gear + 2],
            torque_mean=a[2:3],
            torque_std=a[3:4],
            gear_probs=np.array([probs], np.float64),
            log_prob=a[4:5],
            log_prob_gear=a[5:6],
        )


# --------------------------------------------------------------------------- parity


def random_states(
    n: int, obs_mean: np.ndarray, obs_std: np.ndarray, num_gears: int, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Random (obs, gear_mask) as ``training.export.random_policy_inputs`` draws them (torch-free
    copy): continuous columns mean +- 3 std, gear 1..num_gears, hold allowed, down/up forbidden
    at the ends and otherwise at random 20 % of the time."""
    rng = np.random.default_rng(seed)
    obs = (obs_mean + obs_std * rng.uniform(-3.0, 3.0, size=(n, 4))).astype(np.float32)
    obs[:, 3] = rng.integers(1, num_gears + 1, size=n)
    mask = (rng.random((n, 3)) > 0.2).astype(np.float32)
    mask[:, 1] = 1.0
    mask[obs[:, 3] == 1, 0] = 0.0
    mask[obs[:, 3] == num_gears, 2] = 0.0
    return obs, mask


def onnxruntime_actions(policy: str | Path, obs: np.ndarray, mask: np.ndarray) -> dict:
    """The reference: onnxruntime's outputs and the controller's deterministic action."""
    ref = OnnxPolicy(policy)
    mean, std, _logits = ref._run(obs.astype(np.float32), mask.astype(np.float32))
    a = ref.act_full(obs, mask)
    return {
        "torque_mean": mean.astype(np.float64),
        "torque_std": std.astype(np.float64),
        "gear_probs": a.gear_probs,
        "gear_cmd": a.gear_cmd.astype(np.int64),
        "torque_nm": a.wheel_torque_nm,
    }


def compare_actions(ref: dict, got: dict) -> dict:
    """Differences of the C's outputs from onnxruntime's.

    ``torque_mean/max_rel_diff`` is relative to max(|ref|, 0.01): relative where the mean is
    not tiny, and against 1 % of full-scale torque near zero (where float32 round-off of the
    head's pre-activation, ~1e-7 absolute, would otherwise be an unbounded "relative" error).
    Gear commands are compared everywhere and counted separately where the reference's top two
    probabilities differ by more than 1e-4 (a near-tie may flip on round-off alone).
    """
    d = np.abs(got["torque_mean"] - ref["torque_mean"])
    rel = d / np.maximum(np.abs(ref["torque_mean"]), 1e-2)
    ps = np.sort(ref["gear_probs"], axis=1)
    clear = (ps[:, -1] - ps[:, -2]) > 1e-4
    dis = got["gear_cmd"] != ref["gear_cmd"]
    tq_nm = np.abs(got["torque_nm"] - ref["torque_nm"])
    return {
        "states": len(d),
        "torque_mean/max_abs_diff": float(d.max()),
        "torque_mean/mean_abs_diff": float(d.mean()),
        "torque_mean/max_rel_diff": float(rel.max()),
        "torque_nm/max_abs_diff": float(tq_nm.max()),
        "torque_std/max_abs_diff": float(np.abs(got["torque_std"] - ref["torque_std"]).max()),
        "gear_probs/max_abs_diff": float(np.abs(got["gear_probs"] - ref["gear_probs"]).max()),
        "gear_cmd/disagreements": int(dis.sum()),
        "gear_cmd/disagreements_clear": int((dis & clear).sum()),
        "gear_cmd/clear_states": int(clear.sum()),
    }


def c_actions(library: str | Path, obs: np.ndarray, mask: np.ndarray) -> dict:
    torque, gear, mean, std, _logits, probs, rc = CActor(library).run_batch(obs, mask)
    if np.any(rc != 0):
        raise RuntimeError(f"{library}: {int((rc != 0).sum())} states returned an error code")
    return {
        "torque_mean": mean.astype(np.float64),
        "torque_std": std.astype(np.float64),
        "gear_probs": probs.astype(np.float64),
        "gear_cmd": gear.astype(np.int64),
        "torque_nm": torque.astype(np.float64),
    }


def compare_with_onnxruntime(
    policy: str | Path,
    source_dir: str | Path,
    states: int = 10_000,
    obs: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    seed: int = 0,
    flags: tuple[str, ...] = SHARED_FLAGS,
) -> dict:
    """Build ``source_dir`` (default: the portable strict flags) and compare it with
    onnxruntime on ``obs``/``mask`` (default: ``states`` random states)."""
    lib = build_library(source_dir, flags)
    if obs is None or mask is None:
        meta = OnnxPolicy(policy).metadata
        obs, mask = random_states(
            states,
            np.asarray(meta["obs_mean"]),
            np.asarray(meta["obs_std"]),
            len(meta["gear_ratios"]),
            seed=seed,
        )
    return compare_actions(onnxruntime_actions(policy, obs, mask), c_actions(lib, obs, mask))


RUNTIMES = ("onnxruntime", "c", "c-int8")
"""What ``--runtime`` takes: onnxruntime, the generated float32 C, or the int8 C."""


def open_policy(
    path: str | Path,
    runtime: str = "onnxruntime",
    explore: bool = False,
    seed: int = 0,
    library: str | Path | None = None,
    source_dir: str | Path | None = None,
) -> OnnxPolicy:
    """The policy file on the chosen runtime (the same checks either way)."""
    if runtime == "onnxruntime":
        if library is not None or source_dir is not None:
            raise PolicyError("--c-lib/--c-source need --runtime c (or c-int8)")
        return OnnxPolicy(path, explore=explore, seed=seed)
    if runtime not in RUNTIMES:
        raise PolicyError(f"unknown runtime {runtime!r}; use one of {', '.join(RUNTIMES)}")
    return CPolicy(
        path,
        explore=explore,
        seed=seed,
        library=library,
        source_dir=source_dir,
        int8=runtime == "c-int8",
    )


def add_runtime_arguments(p) -> None:
    """``--runtime``, ``--c-lib``, ``--c-source`` of ``ecoshift controller``."""
    p.add_argument(
        "--runtime",
        choices=RUNTIMES,
        default="onnxruntime",
        help="what runs the actor: onnxruntime, or the generated C through ctypes (docs/deploy.md)",
    )
    p.add_argument(
        "--c-lib", type=Path, help="prebuilt C policy library (.so) for --runtime c; SHA-checked"
    )
    p.add_argument(
        "--c-source", type=Path, help="directory written by `ecoshift export --c` to build from"
    )


def policy_from_args(path: Path, args) -> OnnxPolicy:
    """The policy for the controller's ``--runtime/--c-lib/--c-source/--explore/--seed``."""
    runtime = args.runtime
    if runtime == "onnxruntime" and (args.c_lib or args.c_source):
        runtime = "c"  # a library or source given: it is the C that is meant
    return open_policy(
        path, runtime, args.explore, args.seed, library=args.c_lib, source_dir=args.c_source
    )


def runtime_label(policy) -> str:
    """ "onnxruntime", "C <library>" or "python" (the baseline), for the start-up line."""
    runtime = getattr(policy, "runtime", "python")
    return f"C {policy.library}" if runtime == "c" else runtime
