"""The actor as dependency-free C99 (``ecoshift_policy.c`` / ``.h``), from a policy file.

An ECU has no onnxruntime and no Python. This module reads the actor's weights out of the
policy file (the ONNX graph of ``training/export.py``, read with the ``onnx`` package only: no
torch, no onnxruntime) and writes C that computes the same action:

* the observation normalisation ``(obs - mean) / std`` and the torque scaling
  ``torque_nm = tanh(mean_pre) * torque_scale_nm`` are baked in as constants;
* weights are ``static const`` arrays laid out ``[input][output]`` so each layer is a sequence
  of axpy updates ``y[j] += w[i][j] * x[i]`` over ``j`` — the inner loop has no reduction, so
  GCC vectorises it at ``-O2`` without reassociating float sums (a dot-product layout
  ``y[j] = sum_i w[j][i] x[i]`` stays scalar unless ``-ffast-math``/``-O3`` is allowed);
* the two heads are fused into one ``[hidden][8]`` matrix (2 torque + 3 gear columns, zero
  padded to a multiple of the vector width);
* no heap, no mutable globals, no library but ``<math.h>`` (``<stdint.h>`` for the types).

One entry point::

    int ecoshift_policy_step(const float obs[4], const uint8_t gear_mask[3],
                             float *torque_nm, int8_t *gear_cmd, ecoshift_policy_dist *dist);

It returns 0, or a non-zero ``ECOSHIFT_POLICY_E_*`` code with ``*torque_nm = 0`` and
``*gear_cmd = 0`` (hold) when an input or an output is not finite; ``dist`` (may be NULL)
receives the distribution the action came from: torque mean/std (normalised), the masked gear
logits and the gear probabilities, as the controller's behaviour frames need them. The action is
the deterministic one the controller takes without ``--explore``: the mean torque and the most
probable allowed gear command (hold when the most probable is masked).

The ``--int8`` variant stores each weight matrix as int8 with one float scale per output
channel (symmetric, ``scale_j = max_i |w_ij| / 127``) and accumulates in float:
``y[j] = b[j] + scale_j * sum_i q_ij x_i``. Its accuracy is measured, not assumed
(``ecoshift export --c DIR --int8`` prints it against onnxruntime when a C compiler is there).

The header carries the policy file's SHA-256 (``ECOSHIFT_POLICY_SHA256``, also returned by
``ecoshift_policy_sha256()`` so a built library can be checked against the file it claims to
implement), the control period, the gear decision period, the observation layout and the full
metadata as a comment.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controller.actor_graph import ActorWeights, CExportError, read_actor

__all__ = ["ActorWeights", "CExportError", "export_c", "read_actor", "render_header"]

ABI_VERSION = 1
"""Bumped when the entry point's signature or ``ecoshift_policy_dist`` changes."""
SOURCE_NAME = "ecoshift_policy.c"
HEADER_NAME = "ecoshift_policy.h"
HEAD_WIDTH = 8
"""Fused head columns: [torque mean_pre, torque std_pre, gear down, hold, up, 0, 0, 0]."""
UNROLL = 4
"""Inputs consumed per sweep over a layer's outputs (when the input width is a multiple)."""
CFLAGS_CHECK = ("-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic")
"""The flags the generated source must build with, warning-free."""


# --------------------------------------------------------------------------- C rendering


def _f(x: float) -> str:
    """A float32 as a C float literal that reads back bit-exactly (9 significant digits)."""
    s = f"{float(np.float32(x)):.9g}"
    if "e" not in s and "." not in s and "n" not in s:
        s += ".0"
    return s + "f"


def _array(values: np.ndarray, fmt=_f, per_line: int = 8) -> str:
    """A C initializer: nested braces per row for a 2-D array (``-Wmissing-braces``)."""
    values = np.asarray(values)
    if values.ndim == 2:
        rows = [_array(r, fmt, per_line).replace("\n", "\n    ") for r in values]
        return "{\n    " + ",\n    ".join(rows) + "\n}"
    flat = [fmt(v) for v in values.ravel()]
    lines = [", ".join(flat[i : i + per_line]) for i in range(0, len(flat), per_line)]
    return "{\n    " + ",\n    ".join(lines) + "\n}"


def quantize_per_channel(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric int8 per output channel (column): ``w ~ q * scale[None, :]``.

    A column of zeros gets scale 1 (its q are all 0), so no division by zero reaches the C.
    """
    amax = np.abs(w).max(axis=0)
    scale = np.where(amax > 0, amax / 127.0, 1.0).astype(np.float32)
    q = np.clip(np.rint(w / scale[None, :]), -127, 127).astype(np.int8)
    return q, scale


def fused_head(a: ActorWeights) -> tuple[np.ndarray, np.ndarray]:
    """[hidden, 8] head matrix and [8] bias: torque mean_pre, std_pre, gear down/hold/up, 0s."""
    hid = a.hidden[-1]
    w = np.zeros((hid, HEAD_WIDTH), np.float32)
    b = np.zeros(HEAD_WIDTH, np.float32)
    w[:, 0:2], b[0:2] = a.torque_w, a.torque_b
    w[:, 2:5], b[2:5] = a.gear_w, a.gear_b
    return w, b


def _metadata_comment(meta: dict) -> str:
    text = json.dumps(meta, indent=2, sort_keys=True)
    return "\n".join(" * " + line.replace("*/", "* /") for line in text.splitlines())


def render_header(a: ActorWeights, int8: bool) -> str:
    """``ecoshift_policy.h``: the API, the policy's SHA-256 and metadata."""
    meta = a.metadata
    names = list(meta.get("obs_names", [f"obs{i}" for i in range(a.obs_dim)]))
    layout = "\n".join(
        f" *   obs[{i}] = {n} (mean {float(a.obs_mean[i]):.6g}, std {float(a.obs_std[i]):.6g})"
        for i, n in enumerate(names)
    )
    variant = "int8" if int8 else "float32"
    return f"""/* ecoshift_policy.h -- generated by `ecoshift export --c` from {a.source.name};
 * do not edit.
 *
 * The ecoshift actor (hybrid MPO: Gaussian wheel torque x masked 3-way gear command) as
 * dependency-free C99: no heap, no mutable globals, only <math.h> (and <stdint.h> types).
 * Weights: {variant}{" (per-output-channel scales, float accumulation)" if int8 else ""}.
 *
 * Check a build against its policy file: ECOSHIFT_POLICY_SHA256 (and ecoshift_policy_sha256()
 * of the built library) must equal `sha256sum {a.source.name}` and the manifest's "sha256".
 *
 * Observation layout (physical units; the normalisation is inside):
{layout}
 * gear_mask[3] = (down, hold, up), non-zero = allowed; hold must be allowed.
 * Call once per control period (ECOSHIFT_POLICY_CONTROL_PERIOD_S); the controller allows
 * shifts (down/up) only on every ECOSHIFT_POLICY_GEAR_DECISION_STEPS-th call, as trained.
 *
 * Policy metadata (the ONNX file's ecoshift.* properties):
{_metadata_comment(meta)}
 */
#ifndef ECOSHIFT_POLICY_H
#define ECOSHIFT_POLICY_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {{
#endif

#define ECOSHIFT_POLICY_ABI_VERSION {ABI_VERSION}
#define ECOSHIFT_POLICY_SHA256 "{a.sha256}"
#define ECOSHIFT_POLICY_VARIANT "{variant}"
#define ECOSHIFT_POLICY_OBS_DIM {a.obs_dim}
#define ECOSHIFT_POLICY_NUM_GEAR_COMMANDS 3
#define ECOSHIFT_POLICY_CONTROL_PERIOD_S {float(meta["control_period_s"])!r}
#define ECOSHIFT_POLICY_GEAR_DECISION_STEPS {int(meta.get("gear_decision_steps", 1))}
#define ECOSHIFT_POLICY_TORQUE_SCALE_NM {a.torque_scale_nm!r}
#define ECOSHIFT_POLICY_NUM_WEIGHTS {a.num_weights}

/* return codes of ecoshift_policy_step */
#define ECOSHIFT_POLICY_OK 0
#define ECOSHIFT_POLICY_E_INPUT 1  /* an obs entry is not finite, or hold is masked */
#define ECOSHIFT_POLICY_E_OUTPUT 2 /* the network produced a non-finite value */

/* The distribution the action came from (normalised torque units). */
typedef struct ecoshift_policy_dist {{
    float torque_mean;    /* tanh-bounded, in [-1, 1] */
    float torque_std;     /* in [std_min, 1] */
    float gear_logits[3]; /* masked entries exactly ECOSHIFT_POLICY_MASKED_LOGIT */
    float gear_probs[3];  /* softmax of gear_logits */
}} ecoshift_policy_dist;

#define ECOSHIFT_POLICY_MASKED_LOGIT ({_f(a.masked_logit)})

/* One control step: obs (physical units) and the feasible-shift mask in; wheel torque [N m]
 * (mean torque x ECOSHIFT_POLICY_TORQUE_SCALE_NM) and gear command (-1 down, 0 hold, +1 up)
 * out. dist may be NULL. Returns ECOSHIFT_POLICY_OK, or an error code with torque 0 and hold. */
int ecoshift_policy_step(const float obs[ECOSHIFT_POLICY_OBS_DIM], const uint8_t gear_mask[3],
                         float *torque_nm, int8_t *gear_cmd, ecoshift_policy_dist *dist);

/* The SHA-256 (64 hex digits) of the policy file this source was generated from. */
const char *ecoshift_policy_sha256(void);

/* ECOSHIFT_POLICY_ABI_VERSION of the built library. */
int ecoshift_policy_abi_version(void);

#ifdef __cplusplus
}}
#endif

#endif /* ECOSHIFT_POLICY_H */
"""


def render_source(a: ActorWeights, int8: bool) -> str:
    """``ecoshift_policy.c``: constants and the step function."""
    dims = [a.obs_dim, *a.hidden]
    head_w, head_b = fused_head(a)
    parts = [
        f"/* ecoshift_policy.c -- generated by `ecoshift export --c` from {a.source.name} "
        f"(sha256 {a.sha256}); do not edit. */",
        '#include "ecoshift_policy.h"',
        "",
        "#include <math.h>",
        "",
        f"static const float OBS_MEAN[{a.obs_dim}] = {_array(a.obs_mean)};",
        f"static const float OBS_STD[{a.obs_dim}] = {_array(a.obs_std)};",
        "",
    ]
    mats = [*a.layers, (head_w, head_b)]
    for k, (w, b) in enumerate(mats):
        n_in, n_out = w.shape
        name = f"L{k}" if k < len(a.layers) else "HEAD"
        if int8:
            q, s = quantize_per_channel(w)
            parts.append(
                f"static const int8_t {name}_Q[{n_in}][{n_out}] = "
                f"{_array(q, fmt=lambda v: str(int(v)), per_line=16)};"
            )
            parts.append(f"static const float {name}_S[{n_out}] = {_array(s)};")
        else:
            parts.append(f"static const float {name}_W[{n_in}][{n_out}] = {_array(w)};")
        parts.append(f"static const float {name}_B[{n_out}] = {_array(b)};")
        parts.append("")

    def dense(name: str, n_in: int, n_out: int, x: str, y: str) -> list[str]:
        # y = b + x W as axpy updates over the n_out outputs (contiguous, no reduction), UNROLL
        # inputs per sweep so y is loaded and stored once per UNROLL products: the sum order
        # is fixed here in the source (((y + w0 x0) + w1 x1) + ...), the compiler only widens
        # the j loop, which needs no reassociation.
        u = UNROLL if n_in % UNROLL == 0 else 1
        acc = "acc" if int8 else y
        w = f"(float){name}_Q" if int8 else f"{name}_W"
        terms = " + ".join(f"{w}[i + {k}][j] * x{k}" for k in range(u))
        xs = ", ".join(f"x{k} = {x}[i + {k}]" for k in range(u))
        init = "0.0f" if int8 else f"{name}_B[j]"
        lines = [
            f"    for (j = 0; j < {n_out}; ++j) {acc}[j] = {init};",
            f"    for (i = 0; i < {n_in}; i += {u}) {{",
            f"        const float {xs};",
            f"        for (j = 0; j < {n_out}; ++j) {acc}[j] += {terms};",
            "    }",
        ]
        if int8:
            lines.append(
                f"    for (j = 0; j < {n_out}; ++j) {y}[j] = acc[j] * {name}_S[j] + {name}_B[j];"
            )
        return lines

    width = max(dims[1:])
    body = [
        "const char *ecoshift_policy_sha256(void) { return ECOSHIFT_POLICY_SHA256; }",
        "",
        "int ecoshift_policy_abi_version(void) { return ECOSHIFT_POLICY_ABI_VERSION; }",
        "",
        "static float elu(float x, float alpha) { return x > 0.0f ? x : alpha * expm1f(x); }",
        "",
        "int ecoshift_policy_step(const float obs[ECOSHIFT_POLICY_OBS_DIM], "
        "const uint8_t gear_mask[3],",
        "                         float *torque_nm, int8_t *gear_cmd, ecoshift_policy_dist *dist)",
        "{",
        f"    float xa[{width}], xb[{width}], head[{HEAD_WIDTH}];",
    ]
    if int8:
        body.append(f"    float acc[{width}];")
    body += [
        "    float mean, std, logit[3], prob[3], zmax, zsum;",
        "    int i, j, best;",
        "    *torque_nm = 0.0f;",
        "    *gear_cmd = 0;",
        "    if (!gear_mask[1]) return ECOSHIFT_POLICY_E_INPUT;",
        f"    for (i = 0; i < {a.obs_dim}; ++i) {{",
        "        if (!isfinite(obs[i])) return ECOSHIFT_POLICY_E_INPUT;",
        "        xa[i] = (obs[i] - OBS_MEAN[i]) / OBS_STD[i];",
        "    }",
    ]
    cur, nxt = "xa", "xb"
    for k in range(len(a.layers)):
        body += dense(f"L{k}", dims[k], dims[k + 1], cur, nxt)
        alpha = _f(a.elu_alpha[k])
        body.append(f"    for (j = 0; j < {dims[k + 1]}; ++j) {nxt}[j] = elu({nxt}[j], {alpha});")
        cur, nxt = nxt, cur
    body += dense("HEAD", dims[-1], HEAD_WIDTH, cur, "head")
    body += [
        "    mean = tanhf(head[0]);",
        f"    std = 1.0f / (1.0f + expf(-head[1])) * {_f(a.std_scale)} + {_f(a.std_floor)};",
        "    for (j = 0; j < 3; ++j)",
        "        logit[j] = gear_mask[j] ? head[2 + j] : ECOSHIFT_POLICY_MASKED_LOGIT;",
        "    zmax = logit[0];",
        "    for (j = 1; j < 3; ++j) if (logit[j] > zmax) zmax = logit[j];",
        "    zsum = 0.0f;",
        "    for (j = 0; j < 3; ++j) { prob[j] = expf(logit[j] - zmax); zsum += prob[j]; }",
        "    best = 0;",
        "    for (j = 0; j < 3; ++j) {",
        "        prob[j] /= zsum;",
        "        if (prob[j] > prob[best]) best = j;",
        "    }",
        "    if (!gear_mask[best]) best = 1;",
        "    if (!(isfinite(mean) && isfinite(std) && isfinite(zsum)) || !(zsum > 0.0f))",
        "        return ECOSHIFT_POLICY_E_OUTPUT;",
        "    for (j = 0; j < 3; ++j) if (!isfinite(logit[j])) return ECOSHIFT_POLICY_E_OUTPUT;",
        "    if (dist) {",
        "        dist->torque_mean = mean;",
        "        dist->torque_std = std;",
        "        for (j = 0; j < 3; ++j) {",
        "            dist->gear_logits[j] = logit[j];",
        "            dist->gear_probs[j] = prob[j];",
        "        }",
        "    }",
        f"    *torque_nm = mean * {_f(a.torque_scale_nm)};",
        "    *gear_cmd = (int8_t)(best - 1);",
        "    return ECOSHIFT_POLICY_OK;",
        "}",
        "",
    ]
    return "\n".join(parts + body)


# --------------------------------------------------------------------------- writing


@dataclass(frozen=True)
class CExportReport:
    """What :func:`export_c` wrote."""

    source: Path
    header: Path
    sha256: str
    int8: bool
    weight_bytes: int
    """Bytes of weight and scale constants in the generated source (what the ECU's flash holds)."""
    num_weights: int


def weight_bytes(a: ActorWeights, int8: bool) -> int:
    """Flash bytes of the constants: int8 weights + float scales and biases, or float32."""
    head_w, head_b = fused_head(a)
    mats = [*a.layers, (head_w, head_b)]
    n = 4 * (a.obs_mean.size + a.obs_std.size)
    for w, b in mats:
        n += (w.size + 4 * w.shape[1]) if int8 else 4 * w.size
        n += 4 * b.size
    return n


def _atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def export_c(policy_path: str | Path, out_dir: str | Path, int8: bool = False) -> CExportReport:
    """Write ``out_dir/ecoshift_policy.{c,h}`` for the policy file (float32 or int8 weights)."""
    a = read_actor(policy_path)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise CExportError(f"--c {out}: exists and is not a directory")
    header, source = out / HEADER_NAME, out / SOURCE_NAME
    _atomic_write_text(header, render_header(a, int8))
    _atomic_write_text(source, render_source(a, int8))
    return CExportReport(
        source=source,
        header=header,
        sha256=a.sha256,
        int8=int8,
        weight_bytes=weight_bytes(a, int8),
        num_weights=a.num_weights,
    )


def header_sha256(header_path: str | Path) -> str:
    """The ``ECOSHIFT_POLICY_SHA256`` a generated header declares."""
    p = Path(header_path)
    for line in p.read_text().splitlines():
        if line.startswith("#define ECOSHIFT_POLICY_SHA256 "):
            return line.split('"')[1]
    raise CExportError(f"{p}: no ECOSHIFT_POLICY_SHA256 line (not an ecoshift_policy.h)")
