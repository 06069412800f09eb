"""Stage 1 and stage 2 on ONNX Runtime: the shipped models' ONNX exports, run without torch.

``python -m vbm.train.export_onnx`` writes, beside each checkpoint ``NAME.pt``, the parts of its model as ONNX
graphs (:func:`export_path`):

* stage 1 (:class:`OnnxStage1`): ``NAME.nets.onnx`` (full-resolution scene (B, 4, H, W) and robot poses (B, 3)
  -> the key features ``phi`` (B, C, h, w) and the query features per orientation ``kern`` (B, K, C, n, n),
  already flipped and scaled) and ``NAME.head.onnx`` (the correlation (B, K, h, w) and the scene -> the bias,
  the upsampling, the refinement head and the sigmoid: (B, K, H, W) in [0, 1]). The dense correlation between
  the two is an FFT (:func:`correlate`, scipy), as torch does it (:func:`vbm.policy.nets.correlate`; ONNX has no
  export of ``torch.fft.rfft2``). A U-Net model's ``nets`` gives its logits directly (``logits``). The head takes
  any map size: the planner runs it on the cells it needs alone (:meth:`OnnxStage1.predict_window`).
* stage 2 (:class:`OnnxStage2`): ``NAME.embed.onnx`` ((1, 2, H, W) image features -> the scene embedding mu
  (64,)) and ``NAME.select.onnx`` (candidates (N, D), robot (D,), mu -> (N,) logits; the GAT layers as the dense
  ops of :func:`vbm.policy.gnn.dense_gat`, any N >= 1).

Every file records, in its ONNX metadata, the model's config, the SHA-256 of the checkpoint it was made from
(``vbm.source_sha256``: a checkpoint retrained and shipped again without a new export is refused, not run
stale), the command that wrote it and the largest difference from torch measured at export.

The planner (:class:`vbm.policy.plan.Policy`) picks the runtime by ``policy.runtime`` (:func:`pick_stage1`,
:func:`pick_stage2`): ``auto`` (default) runs the exports where they are there, current and ONNX Runtime is
installed, else torch with a one-line warning naming why; ``onnx`` demands them (a one-line
:class:`RuntimeUnavailable` otherwise); ``torch`` runs the checkpoints on torch.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import numpy as np
from scipy import fft as sfft

from vbm.policy.features import NODE_DIM
from vbm.policy.stage1_spec import SHIPPED, Stage1Base, Stage1Config, fft_size, scene_array

log = logging.getLogger(__name__)

RUNTIMES = ("auto", "onnx", "torch")
STAGE1_PARTS = ("nets", "head")
STAGE2_PARTS = ("embed", "select")
SHIPPED_STAGE2 = Path(__file__).parent / "models" / "stage2_gnn.pt"
EXPORT_COMMAND = "python -m vbm.train.export_onnx"
HEAD_MARGIN = 3  # coarse cells the head's window reaches beyond the cells wanted (6 fine cells >= the 1 + 3 it reads)


class RuntimeUnavailable(RuntimeError):
    """The ONNX export of a model cannot run here (no ONNX Runtime, a missing or stale export): one line saying
    why and what to do."""


def export_path(ckpt: Path, part: str) -> Path:
    """The ONNX file of one part of the model in checkpoint ``ckpt``: ``NAME.pt`` -> ``NAME.<part>.onnx``."""
    ckpt = Path(ckpt)
    return ckpt.with_name(f"{ckpt.stem}.{part}.onnx")


def file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def ort_module():
    """``onnxruntime``, or :class:`RuntimeUnavailable` when it is not installed."""
    try:
        import onnxruntime
    except ImportError as exc:
        raise RuntimeUnavailable(f"ONNX Runtime is not installed ({exc}); pip install onnxruntime") from None
    return onnxruntime


def session(path: Path, threads: int | None = 1):
    """An ONNX Runtime CPU session of ``path``: ``threads`` intra-op threads (None: its default), no inter-op
    pool, full graph optimisation; idle threads do not spin (this machine's cores are shared)."""
    ort = ort_module()
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.inter_op_num_threads = 1
    if threads is not None:
        so.intra_op_num_threads = int(threads)
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.log_severity_level = 3
    try:
        return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    except Exception as exc:  # noqa: BLE001 - any unreadable file: one line
        raise RuntimeUnavailable(f"{path} does not load in ONNX Runtime ({type(exc).__name__}: {exc})") from None


def _open_parts(ckpt: Path, parts: tuple[str, ...], kind: str, threads: int | None) -> tuple[dict, dict]:
    """({part: session}, metadata of the first part) of checkpoint ``ckpt``'s exports, after checking that each
    is there, of ``kind`` and made from this checkpoint (when the checkpoint itself is there)."""
    ckpt = Path(ckpt)
    paths = {p: export_path(ckpt, p) for p in parts}
    missing = [str(p) for p in paths.values() if not p.exists()]
    if missing:
        raise RuntimeUnavailable(f"no ONNX export of {ckpt} ({missing[0]} is missing); run {EXPORT_COMMAND}")
    sha = file_sha256(ckpt) if ckpt.exists() else None
    sessions, meta = {}, None
    for part, path in paths.items():
        sess = session(path, threads)
        md = sess.get_modelmeta().custom_metadata_map
        if md.get("vbm.kind") != f"{kind}.{part}":
            raise RuntimeUnavailable(f"{path} is not the {part} of a {kind} export (found {md.get('vbm.kind')!r})")
        if sha is not None and md.get("vbm.source_sha256") != sha:
            raise RuntimeUnavailable(f"{path} was exported from another {ckpt.name} (stale); run {EXPORT_COMMAND}")
        sessions[part] = sess
        meta = md if meta is None else meta
    return sessions, meta


# ---------------------------------------------------------------------------------------------- stage 1


def correlate(phi: np.ndarray, kern: np.ndarray) -> np.ndarray:
    """The Transporter's dense correlation by FFT (scipy), the same sum as :func:`vbm.policy.nets.correlate`.

    Args:
        phi: (B, C, h, w) float32 key features. kern: (B, K, C, n, n) float32 query features per orientation,
            **already flipped** (the ``nets`` graph's output; odd n).
    Returns:
        (B, K, h, w) float32: ``out[b, k, y, x] = sum_{c, i, j} kern_unflipped[b, k, c, i, j] * phi[b, c, y + i - r,
        x + j - r]``, zero padded, r = n // 2. The zero rows of the padding and the output rows outside the
        'same' window are not transformed (the same values: those transforms are zero or cut away).
    """
    h, w = phi.shape[-2:]
    n = kern.shape[-1]
    r = n // 2
    ph, pw = fft_size(h + n - 1), fft_size(w + n - 1)
    fp = sfft.fft(sfft.rfft(phi, n=pw, axis=-1), n=ph, axis=-2)  # (B, C, ph, pw/2+1)
    fk = sfft.fft(sfft.rfft(kern, n=pw, axis=-1), n=ph, axis=-2)  # (B, K, C, ph, pw/2+1)
    rows = sfft.ifft((fp[:, None] * fk).sum(2), axis=-2)[..., r : r + h, :]
    return sfft.irfft(rows, n=pw, axis=-1)[..., r : r + w].astype(np.float32, copy=False)


class OnnxStage1(Stage1Base):
    """A stage-1 model's ONNX export (module doc) behind :class:`~vbm.policy.stage1_spec.Stage1Base`'s API: the
    same maps as :class:`vbm.policy.model.Stage1Policy` on the same checkpoint (max abs difference in the test,
    ``tests/test_onnx_runtime.py``), without torch."""

    runtime = "onnx"

    def __init__(self, sessions: dict, cfg: Stage1Config, meta: dict, path: Path | None):
        self.sessions, self.cfg, self.meta, self.path = sessions, cfg, meta, path
        self._nets_out = [o.name for o in sessions["nets"].get_outputs()]
        # an export whose head takes any map size (named dims) can run on a window of the map (predict_window)
        self.crops = all(isinstance(d, str) for d in sessions["head"].get_inputs()[0].shape[2:])

    @classmethod
    def load(cls, path: Path | None = None, threads: int | None = 1) -> OnnxStage1:
        """The export of checkpoint ``path`` (default: the shipped one); :class:`RuntimeUnavailable` says why not."""
        path = Path(path) if path is not None else SHIPPED
        sessions, md = _open_parts(path, STAGE1_PARTS, "stage1", threads)
        try:
            cfg = Stage1Config(**json.loads(md["vbm.config"]))
        except (KeyError, ValueError) as exc:
            raise RuntimeUnavailable(f"{export_path(path, 'nets')}: bad model config in its metadata: {exc}") from None
        meta = json.loads(md.get("vbm.meta", "{}"))
        return cls(sessions, cfg, meta, path)

    def predict_batch(
        self, rgb: np.ndarray, height: np.ndarray, robot: np.ndarray, window: tuple[int, int, int, int] | None = None
    ) -> np.ndarray:
        """(B, H, W, 3) uint8, (B, H, W) heights, (B, 3) poses -> (B, K, H, W) float32 in [0, 1].

        ``window``: ``(v0, v1, u0, u1)``, the cells wanted (rows ``v0:v1``, columns ``u0:u1``): on an export that
        crops (``crops``) the head runs on them and :data:`HEAD_MARGIN` coarse cells more, the same values there
        (tested), 0 elsewhere; None, or an export of fixed size: every cell."""
        rgb, height, robot = self._checked_batch(rgb, height, robot)
        scene = scene_array(rgb, height, self.workspace)
        out = self.sessions["nets"].run(None, {"scene": scene, "robot": robot.astype(np.float32)})
        parts = dict(zip(self._nets_out, out, strict=True))
        coarse = parts["logits"] if "logits" in parts else correlate(parts["phi"], parts["kern"])
        if window is None or not self.crops:
            return self.sessions["head"].run(None, {"coarse": coarse, "scene": scene})[0]
        return self._head_window(coarse, scene, window)

    def predict_window(self, ortho, robot_pose, window: tuple[int, int, int, int] | None) -> np.ndarray:
        """:meth:`predict` on the cells of ``window`` only (:meth:`predict_batch`; None: all); (K, H, W)."""
        return self.predict_batch(*self._one(ortho, robot_pose), window)[0]

    def _head_window(self, coarse: np.ndarray, scene: np.ndarray, window: tuple[int, int, int, int]) -> np.ndarray:
        """The head on the coarse cells over ``window`` and :data:`HEAD_MARGIN` around (clipped to the map): its
        upsampling reads one coarse cell beyond each fine cell, its three 3 x 3 convolutions three fine cells, so
        the window's values are those of the whole map's; (B, K, H, W), 0 outside the window."""
        d, (h, w) = self.cfg.downsample, coarse.shape[-2:]
        v0, v1, u0, u1 = (int(i) for i in window)
        r0, r1 = max(v0 // d - HEAD_MARGIN, 0), min(-(-v1 // d) + HEAD_MARGIN, h)
        c0, c1 = max(u0 // d - HEAD_MARGIN, 0), min(-(-u1 // d) + HEAD_MARGIN, w)
        feed = {
            "coarse": np.ascontiguousarray(coarse[..., r0:r1, c0:c1]),
            "scene": np.ascontiguousarray(scene[..., r0 * d : r1 * d, c0 * d : c1 * d]),
        }
        sub = self.sessions["head"].run(None, feed)[0]
        out = np.zeros((*coarse.shape[:2], *scene.shape[-2:]), np.float32)
        out[..., v0:v1, u0:u1] = sub[..., v0 - r0 * d : v1 - r0 * d, u0 - c0 * d : u1 - c0 * d]
        return out


# ---------------------------------------------------------------------------------------------- stage 2


class OnnxStage2:
    """The stage-2 GNN's export (module doc) with :class:`vbm.policy.gnn.TorchStage2`'s interface: ``embed(img)``
    (2, H, W) image features -> (64,) mu; ``likelihood(cand, robot, mu)`` -> (N,) float32 softmax."""

    runtime = "onnx"

    def __init__(self, sessions: dict, meta: dict, path: Path | None):
        self.sessions, self.meta, self.path = sessions, meta, path
        self.node_dim = int(meta.get("node_dim", NODE_DIM))
        self.cost_skip = bool(meta.get("cost_skip", False))

    @classmethod
    def load(cls, path: Path | None = None, threads: int | None = 1) -> OnnxStage2:
        path = Path(path) if path is not None else SHIPPED_STAGE2
        sessions, md = _open_parts(path, STAGE2_PARTS, "stage2", threads)
        return cls(sessions, json.loads(md.get("vbm.meta", "{}")), path)

    def embed(self, img: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(img, dtype=np.float32)[None]
        return self.sessions["embed"].run(None, {"image": x})[0]

    def likelihood(self, cand: np.ndarray, robot: np.ndarray, mu: np.ndarray) -> np.ndarray:
        feed = {"cand": np.asarray(cand, np.float32), "robot": np.asarray(robot, np.float32), "mu": mu}
        logits = self.sessions["select"].run(None, feed)[0]
        e = np.exp(logits - logits.max())  # torch.softmax's steps: shift by the max, exp, normalise
        return e / e.sum()


# ------------------------------------------------------------------------------------------ the choice


def _fallback(runtime: str, what: str, exc: Exception) -> None:
    """``onnx`` demanded: re-raise as one line; ``auto``: a one-line warning, then torch."""
    if runtime == "onnx":
        raise RuntimeUnavailable(f"policy.runtime is onnx but {what} cannot run on it: {exc}") from None
    log.warning("policy: %s runs on torch: %s", what, exc)


def pick_stage1(stage1, runtime: str, threads: int | None, load_torch):
    """The stage-1 model the planner runs. ``stage1``: None (the shipped checkpoint), a checkpoint's path (its
    export, torch only where ``runtime`` is ``torch`` or as the fallback), a model loaded from a checkpoint (its
    ``path``; on torch it is swapped for that checkpoint's export unless ``runtime`` is ``torch``), one built in
    memory on torch (kept, no warning: it has no export; ``onnx`` refuses it) or any other stand-in with
    ``predict`` (kept).
    ``load_torch(path)`` loads a checkpoint on torch (the fallback)."""
    if runtime not in RUNTIMES:
        raise RuntimeUnavailable(f"policy.runtime must be one of {RUNTIMES}, got {runtime!r}")
    if isinstance(stage1, (str, Path)):
        stage1, path = None, Path(stage1)
    elif stage1 is not None and getattr(stage1, "runtime", None) != "torch":
        return stage1  # already on ONNX Runtime, or not a network (e.g. the oracle's A_valid)
    else:
        path = SHIPPED if stage1 is None else getattr(stage1, "path", None)
    if path is None:  # a torch model built in memory has no export: it runs as given
        if runtime == "onnx":
            raise RuntimeUnavailable("policy.runtime is onnx but the stage-1 model was built in memory (no export)")
        return stage1
    if runtime != "torch":
        try:
            return OnnxStage1.load(path, threads)
        except RuntimeUnavailable as exc:
            _fallback(runtime, "stage 1", exc)
    return load_torch(path) if stage1 is None else stage1


def pick_stage2(path: Path | None, runtime: str, threads: int | None, load_torch):
    """The stage-2 GNN the planner runs from checkpoint ``path`` (None: the shipped one): its export, or
    ``load_torch(path)`` (``runtime`` ``torch``, or the fallback of ``auto``)."""
    path = Path(path) if path is not None else SHIPPED_STAGE2
    if runtime != "torch":
        try:
            return OnnxStage2.load(path, threads)
        except RuntimeUnavailable as exc:
            _fallback(runtime, "the stage-2 GNN", exc)
    return load_torch(path)
