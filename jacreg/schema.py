"""The config schema: the documented keys as pydantic models, their defaults and the presets.

Every field of these models is a key of a run config (the README's config table is made
from them, :func:`jacreg.config.reference_markdown`); :mod:`jacreg.config` reads, layers and
validates files against them.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from .core.kernels import MIN_NODES

ApplyTo = Literal["both", "reference", "matching", "none"]
Mode = Literal["global", "local-rigid", "local-non-rigid"]
Method = Literal["jacobian", "opencv-dis", "opencv-farneback", "simpleitk-demons",
                 "simpleitk-bspline"]
Prealign = Literal["none", "translation", "rigid", "similarity", "affine", "auto"]

#: The thesis's determinant threshold of 1 on a 0..255 scale, on the [0, 1] scale used here.
THESIS_DAMPING = 1.0 / 255.0**2


class _Section(BaseModel):
    # inf and NaN are refused for every float key: they would turn node positions into NaN
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


class PeronaMalikConfig(_Section):
    iterations: int = Field(0, ge=0, le=100_000, description="Perona–Malik iterations (0 = off).")
    conductance: float = Field(0.2, gt=0, le=1e3, description="Conductance K (edge threshold).")
    dt: float = Field(0.2, gt=0, le=0.25, description="Explicit time step (stable up to 0.25).")
    function: Literal["exponential", "rational"] = Field(
        "exponential", description="Edge-stopping g(s): exp(-(s/K)^2) or 1/(1+(s/K)^2)."
    )
    conductance_scale: Literal["absolute", "relative"] = Field(
        "absolute",
        description="K on the [0, 1] intensity scale, or relative to the RMS gradient (ITK).",
    )
    apply_to: ApplyTo = Field("both", description="Which images are filtered.")


class BlurConfig(_Section):
    count: int = Field(64, ge=0, le=10_000, description="Passes of a 3x3 Gaussian (blur count B).")
    apply_to: ApplyTo = Field("both", description="Which images are blurred.")


class PreprocessConfig(_Section):
    perona_malik: PeronaMalikConfig = Field(default_factory=PeronaMalikConfig)
    blur: BlurConfig = Field(default_factory=BlurConfig)


class MultiscaleConfig(_Section):
    enabled: bool = Field(True, description="Coarse-to-fine cycles over decreasing blur counts.")
    step: int | None = Field(
        4, ge=1, description="Blur decrement per cycle (None: max(1, B // 8))."
    )
    schedule: Literal["linear", "halving"] | Annotated[
        list[Annotated[int, Field(ge=0, le=10_000)]], Field(min_length=1)
    ] = Field(
        "linear", description="'linear' (B, B-s, ..., 0), 'halving', or an explicit list."
    )
    downsample: bool = Field(
        True,
        description="Run blurred cycles on a mesh downsampled by a power of two (see "
        "downsample_sigma); off in the thesis preset.",
    )
    downsample_sigma: float = Field(
        2.0,
        gt=0,
        le=1e3,
        description="Downsample a cycle by f only while its blur sqrt(B/2) spans at least "
        "this many coarse pixels.",
    )
    skip_quiet: int = Field(
        12, ge=0, le=1_000_000,
        description="A full-size cycle that stops by stop.net_tol or stop.tol within this many "
        "iterations is quiet; after one quiet cycle the schedule skips to its last cycle (the "
        "skipped blurs listed in metrics.json's cycles as skipped_blurs; 0 = off).",
    )
    skip_quiet_levels: bool = Field(
        True,
        description="Count downsampled cycles for skip_quiet too (within 6 iterations more): "
        "after a quiet cycle on a downsampled level the schedule skips the rest of that "
        "level (off: only full-size cycles count).",
    )
    blur_on_level: bool = Field(
        True,
        description="Blur a downsampled cycle's pair on its level (the full-size passes' "
        "variance, after the downsampling) instead of at full size before it; off: blur at "
        "full size.",
    )
    finest_side: int = Field(
        512, ge=0, le=1_000_000,
        description="Images of at least twice this side along their shorter side end on a "
        "mesh halved by powers of two while it keeps at least this many nodes across "
        "(so between this and twice this; never under 32 nodes; the result is resampled "
        "to full size; 0 = a node per pixel at the end); off in the thesis preset.",
    )
    scale_step: bool = Field(
        True,
        description="On a downsampled cycle of an image over 256 px, grow optimize.step by "
        "min(shorter side / 256, f), as the blur and the sigmas grow (off: the same step in "
        "image px at every level).",
    )
    first_downsample_sigma: float = Field(
        1.0,
        gt=0,
        le=1e3,
        description="downsample_sigma for the first halving, from full size to f = 2: a "
        "cycle runs at half size while its blur spans at least this many half-size pixels.",
    )


class RegularizationConfig(_Section):
    weight: float = Field(2.0, ge=0, le=1e6,
                          description="lambda: weight of the neighbour term (0 = off).")
    kind: Literal["neighbour-average", "gaussian", "spring"] = Field(
        "neighbour-average",
        description="Neighbour term: the thesis's weighted 8-neighbour average, none "
        "('gaussian': the sigmas alone), or springs. The sigmas apply with every kind.",
    )
    distance: bool = Field(True, description="Use the distance weight 1/|p_n - p_k|.")
    information: bool = Field(True, description="Use the information weight |gM_n|/|d_n|.")
    fluid_sigma: float = Field(0.0, ge=0, le=500,
                               description="Gaussian sigma (px) on the step field.")
    elastic_sigma: float = Field(2.5, ge=0, le=500,
                                 description="Gaussian sigma (px) on the displacement.")
    scale_with_blur: bool = Field(
        True,
        description="Widen both sigmas by the blur of each cycle: sqrt(sigma^2 + B/2).",
    )
    spring_stiffness: float = Field(
        0.5, ge=0, le=1, description="Spring kind: pull toward the neighbours' mean offset."
    )
    information_unit: Literal["unit", "8-bit"] = Field(
        "unit",
        description="Intensity unit of the information weight |gM_n|/|d_n|: the [0, 1] "
        "scale, or 8-bit 0..255 as in the thesis (1/255 of it).",
    )


class OptimizeConfig(_Section):
    step: float = Field(0.3, gt=0, le=10, description="Step length h in pixels (the thesis: 0.5).")
    adaptive_step: bool = Field(
        False, description="Per-node h: halve when a node's step reverses, regrow up to step."
    )
    damping: float = Field(
        1e-4, ge=0, le=1e6,
        description="d_ref of w_d = min(|d|/d_ref, 1); 0 disables damping."
    )
    objective: Literal["determinant", "normalized-determinant", "ngf", "ngf-relative"] = Field(
        "ngf",
        description="Cost per node: det, det of edge-normalised gradients, or NGF 1 - cos^2 "
        "(ngf-relative: edge_eps a fraction of each image's mean gradient norm, so "
        "contrast-invariant).",
    )
    edge_eps: float = Field(
        0.1, ge=1e-6, le=1e3, description="eps of the edge normalisation g / sqrt(|g|^2 + eps^2)."
    )
    intensity_weight: float = Field(
        30.0, ge=0, le=1e6,
        description="Weight of an added intensity term (R(p) - M_k)^2 (0 = off)."
    )
    plateau_threshold: float = Field(
        0.0, ge=0, le=1e3,
        description="Gradient norm below which a position neither attracts nor holds."
    )
    near_zero: float = Field(
        1e-9, ge=0, le=1e3,
        description="|d| below this is the near-zero class (no sign, no crossing)."
    )
    fold_guard: bool = Field(True, description="Shorten steps that would flip a mesh triangle.")
    regularization: RegularizationConfig = Field(default_factory=RegularizationConfig)
    gradient: Literal["central", "forward"] = Field(
        "central",
        description="Image gradients: central differences, or forward ones (zero on the "
        "last row and column) as in the thesis.",
    )
    keep_inside: bool = Field(
        True, description="Keep nodes within a margin of the image (a tenth of a side, >= 2 px)."
    )
    outside: Literal["replicate", "zero"] = Field(
        "replicate",
        description="What the reference's fields read outside the image: the border's values, "
        "or zero (the thesis preset: a node that leaves the image stops).",
    )
    similarity: Literal["auto", "ssd", "ncc", "mi"] = Field(
        "auto",
        description="Intensity term weighted by intensity_weight: SSD (R(p) - M_k)^2, local "
        "NCC^2 (ANTs CC) or mutual information (Mattes); ncc and mi work across modalities. "
        "auto: ssd when the pair has one contrast (intensity distributions alike), else "
        "mi at weight 0.1 (not ssd) with ngf-relative, damping 0.2 and percentile steps "
        "(P50, h 0.4), and a blur count of 5 unless preprocess.blur.count is set "
        "(metrics: similarity_used).",
    )
    ncc_radius: int = Field(2, ge=1, le=50, description="Window radius (px) of similarity: ncc.")
    mi_bins: int = Field(16, ge=4, le=256, description="Histogram bins per image (similarity mi).")
    max_displacement: float = Field(
        0.25, ge=0, le=10,
        description="Nodes travel at most this fraction of the image side (0 = no bound).",
    )
    integrator: Literal["rk4", "heun", "euler"] = Field(
        "rk4",
        description="Scheme of a node's own step along the unit descent direction: classical "
        "Runge-Kutta 4 (4 evaluations per iteration), Heun (2) or Euler (1).",
    )
    step_scale: Literal["unit", "percentile", "auto"] = Field(
        "auto",
        description="A node's own step length: h for every node (unit), or h min(|grad c_k| / "
        "P, 1) with P the step_percentile of the cost gradient's norm over the moving nodes "
        "(percentile: weak, noisy gradients move less); auto: percentile in global mode, unit "
        "in the local modes (one mesh-wide P would couple their regions).",
    )
    step_percentile: float = Field(
        50.0, gt=0, le=100,
        description="Percentile P of |grad c| that takes a full step h (step_scale: percentile).",
    )
    cost_gradient: Literal["analytic", "difference"] = Field(
        "analytic",
        description="The cost's gradient: analytic, or central differences of the sampled cost "
        "at +-0.5 px of the cycle's mesh (the SSD term or none: similarity ncc and mi keep the "
        "analytic one; the numpy path, not the kernels).",
    )
    compiled: bool = Field(
        True,
        description="Permit the iteration's compiled kernels (numba, both cores; opt-in: they "
        f"run with JACREG_KERNELS=1) on meshes of {MIN_NODES} nodes or more where they apply "
        "(the same results to float32 rounding); off: the numpy path everywhere, whatever "
        "JACREG_KERNELS says; off in the thesis preset.",
    )


class StopConfig(_Section):
    patience: int = Field(10, ge=0, description="SAD rises tolerated per cycle before stopping.")
    max_iterations: int = Field(500, ge=1, le=1_000_000, description="Iterations per cycle.")
    tol: float = Field(1e-3, ge=0, le=1e3,
                       description="Stop a cycle when mean |v| (px) falls below.")
    stall: int = Field(
        0, ge=0, le=1_000_000,
        description="Stop a full-size cycle after this many iterations without a new lowest "
        "cost (0 = off).",
    )
    net_tol: float = Field(
        0.004, ge=0, le=1e3,
        description="Stop a cycle when the nodes' mean net motion over the last 6 iterations, "
        "per iteration, falls under this (px; the downsampled cycles too with "
        "net_tol_downsampled); unlike tol, nodes stepping back and forth do not count as "
        "moving (0 = off).",
    )
    net_tol_downsampled: bool = Field(
        True,
        description="Apply net_tol (image px) to the cycles on a downsampled mesh too; off, "
        "they stop by patience or tol only.",
    )


class OutputConfig(_Section):
    folder: str | None = Field(None, description="Output folder (the CLI's -o wins).")
    snapshots: int = Field(0, ge=0, description="Save the mesh every N iterations (0 = off).")
    pictures: Literal["all", "basic", "none"] = Field(
        "all", description="Pictures drawn: all, basic or none (see the output folder list)."
    )
    report: bool = Field(
        True, description="Write report.html (a page of the pictures and numbers) last."
    )


class RunConfig(_Section):
    """A whole experiment; see the README's config reference for every key."""

    preset: Literal["thesis", "default"] | None = Field(
        None, description="Named settings layered under the file: 'thesis' or 'default'."
    )
    reference: str | None = Field(None, description="Reference (fixed) image path.")
    matching: str | None = Field(None, description="Matching (moving) image path.")
    ground_truth: str | None = Field(None, description="Optional .npy field (H, W, 2).")
    reference_mask: str | None = Field(
        None, description="Optional mask image of the reference (nonzero = inside): positions "
        "outside exert no force and the metrics are taken inside only."
    )
    matching_mask: str | None = Field(
        None, description="Optional mask image of the matching image (nonzero = inside): its "
        "pixels outside take no own step and do not enter the similarity statistics."
    )
    mode: Mode = Field("global", description="global, local-rigid or local-non-rigid.")
    method: Method = Field("jacobian", description="jacobian or a baseline.")
    prealign: Prealign = Field(
        "auto",
        description="Global transform estimated first (none, translation, rigid, similarity, "
        "affine, or auto: the best of similarity, rigid and translation that the guard keeps); "
        "kept only when it makes the pair more alike, the registration starts from it and "
        "every output is of the composed map.",
    )
    prealign_contrast_map: bool = Field(
        True,
        description="On a pair of two contrasts (the check of optimize.similarity: auto, made "
        "whatever that key is set to), estimate and judge the pre-alignment on the matching "
        "image mapped to the reference's contrast (the reference's mean per matching "
        "intensity), when that map explains at least half of the reference's variance over at "
        "least 512 pixels; the registration itself sees the original images; off in the "
        "thesis preset.",
    )
    preprocess: PreprocessConfig = Field(default_factory=PreprocessConfig)
    multiscale: MultiscaleConfig = Field(default_factory=MultiscaleConfig)
    optimize: OptimizeConfig = Field(default_factory=OptimizeConfig)
    stop: StopConfig = Field(default_factory=StopConfig)
    output: OutputConfig = Field(default_factory=OutputConfig)


class BatchConfig(_Section):
    """The ``batch:`` section of a ``jacreg batch`` config (not a key of a single run)."""

    reference: Literal["fixed", "previous"] = Field(
        "fixed", description="fixed: every frame to `reference`; previous: frame k to frame "
        "k-1 (the first to `reference`), the fields composed back to `reference`."
    )


#: Settings layered under a config file by ``preset:``.
PRESETS: dict[str, dict[str, Any]] = {
    # The thesis's chapter-5 settings: ITK's relative Perona-Malik conductance 0.2
    # (K_eff = sqrt(2) 0.2 x the RMS gradient, exponential edge stop, ITK's stable 2-D
    # time step 0.125), 32 blur passes with multi-scale, forward-difference gradients,
    # the 8-neighbour weighted average with both weights (the information weight in
    # 8-bit units), no fold guard, nodes free to leave the image, and a node per pixel
    # in every cycle (no downsampled cycles).
    "thesis": {
        "prealign": "none",
        "prealign_contrast_map": False,
        "preprocess": {
            "perona_malik": {"conductance": 0.2, "conductance_scale": "relative",
                             "dt": 0.125, "function": "exponential"},
            "blur": {"count": 32},
        },
        "multiscale": {"enabled": True, "schedule": "linear", "step": None, "downsample": False,
                       "skip_quiet": 0, "scale_step": False,
                       "skip_quiet_levels": False, "blur_on_level": False,
                       "finest_side": 0},
        "stop": {"patience": 10, "max_iterations": 500, "tol": 1e-3, "stall": 0,
                 "net_tol": 0.0, "net_tol_downsampled": False},
        "optimize": {
            "objective": "determinant",
            "step": 0.5,
            "damping": THESIS_DAMPING,
            "plateau_threshold": 0.0,
            "intensity_weight": 0.0,
            "similarity": "ssd",
            "adaptive_step": False,
            "fold_guard": False,
            "near_zero": 1e-9,
            "gradient": "forward",
            "keep_inside": False,
            "outside": "zero",
            "max_displacement": 0.0,
            "integrator": "rk4",
            "step_scale": "unit",
            "step_percentile": 99.0,
            "cost_gradient": "analytic",
            "compiled": False,
            "regularization": {
                "kind": "neighbour-average",
                "weight": 1.0,
                "distance": True,
                "information": True,
                "fluid_sigma": 0.0,
                "elastic_sigma": 0.0,
                "scale_with_blur": False,
                "information_unit": "8-bit",
            },
        },
    },
    "default": {},
}
