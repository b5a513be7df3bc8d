"""Typed configuration for SP-SLAM and the pipeline around it.

Every hyper-parameter lives in a frozen dataclass with a docstring per field. The defaults are the
paper's (SP-SLAM, Hong et al., IEEE TCSVT) unless a field's docstring says otherwise. Recipes
(YAML) override them; an unknown key is an error, so a typo never silently falls back to a default.

Every field carries its valid values: a ``Literal`` type lists the choices of a string field,
and a numeric field is ``Annotated`` with its :class:`Range`. ``from_dict`` checks them all while
it builds the config, so a bad value fails before any work starts, naming the key and the
allowed values.

``from_dict`` builds a :class:`Config` from nested plain data (a :class:`ConfigError` names a
bad key or value); ``to_dict`` is its inverse, so the resolved config can be saved and reloaded
exactly. The checking machinery is
:mod:`spslam.checked`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Annotated, Any, Literal

from .checked import (
    Checked,
    Fraction,
    NonNeg,
    NonNegInt,
    Pattern,
    Pos,
    PosInt,
    Range,
    build,
)
from .checked import ConfigError as ConfigError  # from_dict's error, importable from here

Topic = Annotated[str, Pattern(r"(/[A-Za-z0-9_~{}]+)*",
                               "'' (choose) or an absolute topic name (/a/b)")]


@dataclass(frozen=True)
class VolumeConfig(Checked):
    voxel_size: Pos = 0.04
    """Edge of a sparse voxel in metres."""
    truncation: Pos = 0.08
    """Truncation distance tr in metres; also the allocation band around observed surfaces."""
    embed_dim: PosInt = 8
    """Dimension of the embedding stored at each voxel corner."""
    fusion: bool = False
    """Fuse new encoded voxels into the global volume by weighted averaging (the paper: True).
    False: only insert corners not yet allocated, so the encoded priors initialise the map and
    mapping alone changes it afterwards. False is the default because it tracked better in every
    case measured (fusing re-observed corners moves a surface mapping has already fitted, and
    tracking then follows it); with ground-truth poses fusion gives the better mesh. The numbers:
    README, "Defaults, measured"."""
    fusion_mode: Literal["average", "residual"] = "residual"
    """What the weighted average updates. 'average' (the paper's equation on the embeddings):
    ``V_g = (V_g W_g + V_m W_m) / (W_g + W_m)``, which also pulls embeddings that mapping has
    optimised back towards the new frame's raw codes. 'residual': the same average of the encoded
    codes (the prior), with the embeddings moved by the prior's change, so what mapping learned
    on top of the prior is kept (it tracked better than 'average': README, "Defaults,
    measured")."""
    max_depth: Pos = 10.0
    """Depth readings beyond this (metres) are ignored when encoding and sampling."""
    min_depth: NonNeg = 0.1
    """Depth readings below this (metres) are treated as invalid."""
    band_voxels: NonNegInt = 3
    """Allocation dilation, in voxels per axis, around the corners that encoded points reach. A ray
    sample within tr of the observed depth D lies within tr * |d| of the observed point (|d| the
    ray direction's length with camera z = 1, up to about 1.5 at wide-angle image corners), so
    ceil(1.5 * tr / voxel_size) = 3 makes every such sample find all 8 corners of its voxel."""
    band_init: Literal["zero", "projective"] = "zero"
    """The code of a band corner (allocated by the dilation, never encoded). 'zero' (default): a
    zero embedding, which the pretrained decoder reads as a surface nearby (TSDF about -0.2), so
    until mapping has fitted it the band is full of surfaces that are not there. 'projective'
    (not in the paper): the first frame that sees the corner in front of its surface
    (or within tr behind it) gives it the code, among the frame's freshly encoded ones, whose
    decoded TSDF is nearest the corner's projective TSDF ``(D - z) / tr``; a corner no frame has
    seen that way yet is checked again for ``band_init_window`` frames. Measured: README,
    "Defaults, measured"."""
    band_init_window: PosInt = 30
    """Frames for which a band corner not yet seen keeps being checked (projective band_init)."""


@dataclass(frozen=True)
class EncoderConfig(Checked):
    hidden: PosInt = 64
    """Width of the point encoder's hidden layers (3 FC layers: 6 -> 64 -> 64 -> 64 -> 8)."""
    weights: str = "shipped"
    """'shipped' for the package's pretrained weights (spslam/weights/point_encoder.pt, checked
    against the sha256 in point_encoder.json), 'random' for a seeded random encoder, or a path to
    a weights file written by ``spslam-pipeline pretrain-encoder``."""
    init: Literal["encoder", "normal"] = "encoder"
    """How new voxel-corner embeddings start: 'encoder' (the paper: encoded scene priors, fused)
    or 'normal' (the ablation: every allocated corner gets a seeded N(0, init_std) embedding and
    nothing is encoded or fused)."""
    init_std: NonNeg = 0.01
    """Standard deviation of the 'normal' embedding init."""
    init_decoder: bool = True
    """With ``init: encoder``, start the geometry decoder from the decoder pretrained with the
    encoder (stored in the weights file; its architecture must match ``decoder.*``), so the
    encoded codes are decoded right from the first frame. False: a seeded random decoder."""
    full_weight_points: PosInt = 32
    """A corner's frame weight is min(n / full_weight_points, 1), with n the points pooled there."""
    normal_radius_px: PosInt = 2
    """Pixel offset used to estimate normals from the depth image by finite differences."""
    pixel_stride: PosInt = 2
    """Encode every pixel_stride-th pixel per image axis (normals still use the full image).
    1 encodes every pixel (the README gives the measured costs per frame); at 2 a 4 cm voxel face
    at 3 m still holds ~40 points. The corner weights
    min(n / full_weight_points, 1) see the reduced density."""


@dataclass(frozen=True)
class TriplaneConfig(Checked):
    cell: Pos = 0.04
    """Cell size of the colour feature planes in metres."""
    feat_dim: PosInt = 32
    """Channels of each colour feature plane."""
    grow_margin: NonNeg = 0.5
    """Extra extent (metres) added on each side when the planes grow to cover new surface."""
    init_std: NonNeg = 0.01
    """Standard deviation of the normal init of new tri-plane cells."""


@dataclass(frozen=True)
class DecoderConfig(Checked):
    hidden: PosInt = 32
    """Hidden width of the geometry and colour decoders (2 layers each)."""
    layers: PosInt = 2
    """Number of hidden layers of each decoder."""
    point_input: Literal["none", "world", "periodic"] = "none"
    """What of the point the geometry decoder sees beside its interpolated embedding (the
    paper's F(p, TriLerp(p, V_g)) leaves it open): 'none' (default: the embedding alone, so the
    decoder is translation-invariant and the one pretrained with the encoder fits it), 'world'
    (the world coordinates) or 'periodic' (sin and cos of 2 pi x / voxel size per axis). A world-
    coordinate decoder fitted on the first frames cannot decode the codes of surfaces facing other
    ways (README, "The method, as implemented")."""


@dataclass(frozen=True)
class RenderConfig(Checked):
    n_uniform: PosInt = 32
    """Nc: samples uniformly spread in [near_factor * D, far_factor * D]."""
    n_surface: PosInt = 11
    """Nf: samples within truncation of the observed depth D."""
    near_factor: Pos = 0.2
    """n1: start of the uniform interval as a fraction of the depth."""
    far_factor: Pos = 1.02
    """n2: end of the uniform interval as a fraction of the depth."""
    color_min_weight: NonNeg = 1e-4
    """Samples with a compositing weight at or below this skip the colour decoder (their
    contribution to the rendered colour is negligible); 0 decodes every sample."""
    fused: bool = True
    """Tracking renders and scores its rays with the fused C kernel
    (:func:`spslam.native.render_loss`: the same loss and pose gradient to float rounding, about
    1.5 times faster per iteration) where it applies (the CPU with the C kernels, decoders of
    :func:`spslam.field.mlp` with no point input); False: the torch code."""
    fused_mapping: bool = True
    """Mapping and refinement too (:func:`spslam.native.render_grads`: the field's and poses'
    gradients, equal to the torch code's to float rounding; about 1.1 times faster per
    iteration), where it applies as for ``fused``. On the tuning split (tune-wide, 2026-12-23)
    the slam pass with it was as accurate as with the torch code (better in 5 of 8 cases, the
    means within 0.1 cm; the default scene's seeds, which move together under rounding-only
    changes, came out about 0.05 cm worse); False: the torch code (README, "Defaults,
    measured")."""


@dataclass(frozen=True)
class LossConfig(Checked):
    rgb: NonNeg = 10.0
    """lambda_rgb."""
    depth: NonNeg = 0.1
    """lambda_depth."""
    sdf: NonNeg = 1000.0
    """lambda_sdf."""
    free_space: NonNeg = 20.0
    """lambda_fs."""


@dataclass(frozen=True)
class TrackingConfig(Checked):
    enabled: bool = True
    """False uses the ground-truth poses (mapping-only runs and ablations)."""
    pixels: PosInt = 1024
    """Mt: pixels sampled per tracking iteration."""
    iters: NonNegInt = 6
    """It: tracking iterations per frame."""
    iters_no_velocity: NonNegInt = 0
    """Iterations for a frame tracked without a velocity prediction (frame 1, or every frame when
    const_velocity is off, whichever is larger with ``iters``): it starts from the previous pose,
    and Adam's steps of about lr per iteration need more of them to cover a whole frame's motion."""
    lr_rot: NonNeg = 0.001
    """Adam learning rate of the rotation quaternion."""
    lr_trans: NonNeg = 0.002
    """Adam learning rate of the translation."""
    const_velocity: bool = True
    """Start each frame from a constant-velocity prediction."""
    resample: bool = False
    """False (default) draws one batch of pixels per frame, so the losses compared to keep the
    best pose are of the same pixels; True draws new pixels every iteration (the paper). False
    tracked better (README, "Defaults, measured")."""
    odometry: Literal["none", "first", "always"] = "first"
    """Where frame-to-frame RGB-D odometry (:mod:`spslam.odometry`) gives the tracking start:
    'none' (the paper: the constant-velocity prediction, or the previous pose for a frame
    without one), 'first' (default, not in the paper: frames without a velocity prediction,
    i.e. frame 1, or every frame with const_velocity off), 'always' (every frame; the prediction
    is odometry's initial guess; about 0.3 s per 640x480 frame on 2 CPU cores). Where odometry
    fails the usual start is kept. Measured: README, "Defaults, measured"."""
    odometry_scale: PosInt = 1
    """Odometry runs on every this-many-th pixel per axis (2: about 4 times cheaper)."""
    odometry_coverage: Fraction = 0.0
    """Also start a frame from odometry when less than this fraction of its pixels, at the
    predicted pose, lie on the part of the map earlier frames observed (``health.hit_stride``
    grid): fast turns into unseen parts, where the map constrains the pose least. 0: off."""
    odometry_trust_m: NonNeg = 0.0
    """Where tracking started from odometry, keep the tracked pose within this distance of
    odometry's (and ``odometry_trust_deg``), moving it back along the way between them: the
    map cannot pull a frame further than this from what the images say. 0 (default): off."""
    odometry_trust_deg: NonNeg = 0.15
    """The angle of ``odometry_trust_m``'s region."""
    weak_geometry: NonNeg = 0.01
    """Damp each translation step along a direction the frame's surfaces barely face: by
    ``min(1, lambda / weak_geometry)``, lambda that direction's share of the normals' scatter
    (:mod:`spslam.constraint`; two walls leave the line where they meet near 0). Depth cannot
    fix the camera along such a direction, so the start (odometry's, see
    ``weak_geometry_odometry``) keeps it, less what the colour term moves. 0: off (the paper).
    Frames of no scene of the ``tune`` split nor of wide 10 fall under 0.01 (their tracking is
    unchanged); on the sweep and loop scenes wide 11 and 12 it keeps tracking from sliding
    along the walls: README, "Defaults, measured"."""
    weak_geometry_odometry: bool = True
    """With ``weak_geometry``: a frame whose weakest direction is under the threshold starts
    from RGB-D odometry (its colour term sees motion along that direction; the
    constant-velocity start only continues the last frames' motion)."""
    observed_only: bool = False
    """Track with the pixels whose depth point, at the start pose, lies in a voxel whose 8
    corners earlier frames settled (encoded, or a projective band init: ``volume.band_init``;
    fall back to all pixels where fewer than an eighth are): rays into parts the map has not
    seen yet carry no information on the pose, only a pull towards the parts it has. False
    (default, the paper): every pixel with valid depth. Measured: README, "Defaults, measured"."""
    recover_ratio: NonNeg = 3.0
    """Re-track a frame whose tracked loss exceeds this multiple of the running median
    (``health.loss_window`` frames, the ``loss_spike`` flag's rule) from the odometry start, with
    ``iters_no_velocity`` iterations, and keep the result of lower loss; 0 (the paper) turns it
    off. Not in the paper."""
    recover_rise: NonNeg = 0.0
    """With ``recover_ratio``: re-track only when the loss is also above this multiple of the
    median of the last 3 tracked frames' losses (a sudden rise). 0: off. Measured with 2
    (README, "Defaults, measured"): it spares the generated scenes 19-43 % of their tracking
    iterations at no cost in accuracy, but TUM fr1/rpy lost its four re-tracks and 1 cm."""
    outlier_ratio: NonNeg = 10.0
    """Leave out of a frame's tracking the rays whose loss at the starting pose is above this
    multiple of the median ray loss (the same rays in every iteration, so the losses whose
    lowest picks the pose stay comparable): content the map has not fitted yet, which renders
    centimetres off, no longer pulls the pose. 0: off (the paper). Not in the paper; measured
    (README, "Defaults, measured")."""


@dataclass(frozen=True)
class PixelDBConfig(Checked):
    per_frame: PosInt = 15000
    """Mk: pixels of every frame kept in the runtime pixel database."""


@dataclass(frozen=True)
class LearningRates(Checked):
    """Adam learning rates of the scene field and the poses (``mapping.lr``, ``refine.lr``)."""

    embed: NonNeg = 0.004
    """The voxel embeddings."""
    plane: NonNeg = 0.004
    """The tri-planes."""
    decoder: NonNeg = 0.001
    """Both decoders."""
    pose: NonNeg = 0.001
    """The optimised poses."""


@dataclass(frozen=True)
class CheckpointConfig(Checked):
    """In-stage checkpoints of a long stage (``slam.checkpoint``, ``refine.checkpoint``)."""

    every: PosInt = 50
    """Save the whole state every this many steps (slam: frames, refine: iterations)."""
    keep: NonNegInt = 2
    """Complete checkpoints kept on disk."""


@dataclass(frozen=True)
class MappingConfig(Checked):
    every: PosInt = 5
    """Map every this many frames."""
    pixels: PosInt = 2048
    """Mp: rays per mapping iteration, spread over the selected frames."""
    iters: NonNegInt = 20
    """Im: mapping iterations per mapping step."""
    iters_first: NonNegInt = 300
    """Mapping iterations on the first frame, when the decoders are still untrained (100 left the
    first map's loss far from converged: README, "Defaults, measured")."""
    heldout_every: Annotated[int, Range(0, exclude=(1,))] = 0
    """0: every frame feeds the map. k > 0: frames with (index + 1) % k == 0 are tracked but
    neither fused into the volume nor stored in the pixel database, so they never enter mapping
    (set eval.heldout_every to the same k to measure rendering on unseen views)."""
    n_recent: NonNegInt = 20
    """Most recent frames always selected."""
    n_covisible: NonNegInt = 90
    """Frames drawn among those co-visible with the current frame."""
    n_random: NonNegInt = 90
    """Frames drawn among all earlier frames."""
    covis_threshold: Fraction = 0.10
    """A frame is co-visible when more than this fraction of its sampled points land in the current
    frame."""
    covis_samples: PosInt = 256
    """Pixels per frame projected to estimate co-visibility."""
    lr: LearningRates = field(default_factory=LearningRates)
    """Adam learning rates of a mapping step (the poses: the selected frames')."""
    optimise_poses: bool = True
    """Optimise the selected frames' poses with the map (the paper). False keeps tracked poses."""
    weak_geometry: NonNeg = 0.01
    """Damp each selected frame's translation steps along the directions its surfaces barely
    face, as ``tracking.weak_geometry`` does in tracking (same threshold meaning): mapping's
    joint pose updates slid those frames along the walls too. 0: off (the paper)."""
    pose_settle: NonNegInt = 0
    """Frames after which a selected frame's pose steps shrink: a frame ``a`` frames older than
    the current one moves by ``min(1, pose_settle / a)`` times the step the optimiser took
    (rotation and translation), so that old frames, already mapped many times, stop taking the
    full step of a fresh optimiser on a few rays each. 0: off (the paper: every selected pose
    takes the full step)."""
    strategy: Literal["pixeldb", "keyframe"] = "pixeldb"
    """'pixeldb' (the paper's) or 'keyframe' (the KF-strategy ablation)."""
    keyframe_every: PosInt = 4
    """KF strategy: a keyframe every this many frames."""
    kf_covisible: NonNegInt = 18
    """KF strategy: co-visible keyframes per mapping step."""
    kf_recent: NonNegInt = 2
    """KF strategy: most recent keyframes per mapping step."""


@dataclass(frozen=True)
class SlamConfig(Checked):
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    """Save the whole SLAM state every ``checkpoint.every`` frames."""
    deterministic: bool = True
    """Use deterministic algorithms (bitwise reproducible on the CPU)."""
    threads: NonNegInt = 0
    """torch intra-op threads; 0 keeps torch's default."""
    ray_groups: PosInt = 2
    """Tracking, mapping and refinement compute each iteration's rays as this many fixed groups,
    one thread each (:mod:`spslam.raygroups`): the same loss and gradient up to float summation
    order, and the same bits on any machine for a given value. 1 is the plain computation."""
    min_depth_fraction: Fraction = 0.01
    """A frame with less than this fraction of its pixels within [volume.min_depth,
    volume.max_depth] has no valid depth: tracking and mapping skip it (its pose is the
    constant-velocity prediction, nothing of it enters the map)."""


@dataclass(frozen=True)
class HealthConfig(Checked):
    """Thresholds of the per-frame health flags and the scan verdict (:mod:`spslam.health`); not
    the paper's (it has none). Chosen on generated scenes, see the README ("Scan verdict")."""

    min_depth_fraction: Fraction = 0.3
    """Flag ``low_depth``: under this fraction of the frame's pixels have depth within
    [volume.min_depth, volume.max_depth]."""
    loss_ratio: Pos = 3.0
    """Flag ``loss_spike``: tracking loss above this many times the running median."""
    loss_window: PosInt = 20
    """The running median is over the last this many tracked frames' losses."""
    loss_min_history: PosInt = 5
    """No ``loss_spike`` flag before this many tracked frames have a loss."""
    jump_m: Pos = 0.025
    """Flag ``pose_jump``: tracking moved the pose more than this (metres) from the
    constant-velocity prediction it started from."""
    jump_deg: Pos = 1.2
    """Flag ``pose_jump``: or turned it more than this (degrees)."""
    min_map_hit: Fraction = 0.8
    """Flag ``off_map``: under this fraction of the frame's depth points, placed with the tracked
    pose, lie in allocated voxels of the map so far."""
    hit_stride: PosInt = 8
    """The ``off_map`` measure uses every this-many-th pixel per axis."""
    min_geometry: Fraction = 0.01
    """Flag ``weak_geometry``: the smallest eigenvalue of the frame's normals' scatter (0 .. 1/3,
    :mod:`spslam.constraint`) is under this: a direction of translation no surface faces."""
    suspect_frames: NonNegInt = 1
    """Verdict ``suspect`` when at least this many frames are flagged."""
    failed_fraction: Fraction = 0.25
    """Verdict ``failed`` when at least this fraction of the frames are flagged (for a reason
    other than ``weak_geometry``)..."""
    failed_run: PosInt = 10
    """... or this many frames of a run (``failed_gap``), among them one flagged for more than
    ``loss_spike`` (``low_depth``, ``pose_jump`` or ``off_map``)..."""
    failed_gap: NonNegInt = 1
    """A run of flagged frames goes on over at most this many unflagged frames at a time (0:
    consecutive frames only). A tracker that lost the camera is not flagged on every frame: on
    wide scene 11 with weak-geometry tracking off (47 cm) the frames around its failure at
    124-135 were flagged on ten of twelve."""
    loss_alone_fails: bool = False
    """... or (true) flagged for anything but ``weak_geometry``, ``loss_spike`` alone included.
    False: the loss climbs 20-50x over a dozen frames by itself while the camera turns to content
    no frame has encoded yet (README, "Scan verdict"), which failed well-tracked scans."""


@dataclass(frozen=True)
class IngestConfig(Checked):
    format: Literal["auto", "tum", "replica", "scannet", "7scenes", "neuralrgbd", "redwood",
                    "rosbag"] = "auto"
    """Source layout: auto, tum, replica, scannet, 7scenes, neuralrgbd, redwood, rosbag."""
    stride: PosInt = 1
    """Keep every stride-th frame."""
    start: NonNegInt = 0
    """First frame index (after association) to keep."""
    end: Annotated[int, Range(-1)] = -1
    """One past the last frame index to keep; -1 for all."""
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    """MCAP chunk compression: zstd, lz4 or none."""
    max_time_diff: NonNeg = 0.02
    """Maximum timestamp difference (s) when associating colour and depth."""
    color_topic: Topic = ""
    """ROS 2 bags: the colour topic (Image or CompressedImage); '' chooses one (see
    pipeline/sources/rosbag.py). An error for other formats."""
    depth_topic: Topic = ""
    """ROS 2 bags: the depth topic (Image or compressedDepth CompressedImage); '' chooses one."""
    info_topic: Topic = ""
    """ROS 2 bags: the CameraInfo topic; '' takes the one beside the colour (else depth) topic."""


@dataclass(frozen=True)
class EvalConfig(Checked):
    max_time_diff: NonNeg = 0.02
    """Maximum timestamp difference (s) when associating estimated and ground-truth poses."""
    align: Literal["se3", "sim3", "none"] = "se3"
    """Trajectory alignment before ATE: se3 (rigid, no scale), sim3 (with scale) or none."""
    rpe_delta: Pos = 1.0
    """RPE pair distance, in rpe_unit."""
    rpe_unit: Literal["frames", "seconds"] = "frames"
    """Unit of rpe_delta: frames or seconds."""
    recon_points: PosInt = 100000
    """Points sampled (seeded) on each mesh for accuracy / completion."""
    threshold: Pos = 0.05
    """Distance (m) under which a sampled point counts as matched (precision, recall, F1)."""
    cull_gt: bool = True
    """Cull the ground-truth mesh to what the ground-truth cameras saw (frustum + depth test);
    applies only where cameras and depth are known (workspace mode)."""
    cull_tolerance: NonNeg = 0.03
    """Occlusion tolerance (m) of the culling depth test."""
    mesh_align: Literal["first_pose", "trajectory", "none"] = "first_pose"
    """How the predicted mesh is brought into the ground-truth world before the reconstruction
    metrics, when both trajectories are given: first_pose (T_gt @ T_est^-1 of the first matched
    frame: the estimate's world anchored at its start; robust for short or straight paths),
    trajectory (the ATE alignment, position-only: ill-posed for short or straight paths) or none."""
    heldout_every: PosInt = 10
    """Rendering metrics on every heldout_every-th frame (indices k-1, 2k-1, ...)."""
    render_stride: PosInt = 4
    """Render every render_stride-th pixel per image axis of a held-out frame."""


@dataclass(frozen=True)
class MeshConfig(Checked):
    step: Pos = 0.02
    """Marching-cubes grid step in metres (the surface is extracted on a global grid of this
    spacing, over the allocated voxels only)."""
    block_voxels: PosInt = 16
    """Marching cubes runs block by block, a block spanning about this many voxels per axis, so
    memory stays bounded for large scenes."""
    cull: Literal["frustum", "frustum+depth"] = "frustum+depth"
    """Culling rule: 'frustum' keeps faces inside some estimated camera's frustum; 'frustum+depth'
    also removes faces behind every camera's observed depth by more than ``tolerance``."""
    tolerance: NonNeg = 0.03
    """Depth-test tolerance of the 'frustum+depth' rule, metres. The same as the evaluation's
    ground-truth culling (eval.cull_tolerance): a larger one keeps grazing-angle faces that the
    culled ground truth lacks, which costs precision."""
    frame_stride: PosInt = 1
    """Cull against every frame_stride-th camera (and depth frame)."""
    min_component_faces: NonNegInt = 50
    """Clean-up removes connected components with fewer faces than this (0 keeps all)."""
    min_component_diameter: NonNeg = 0.0
    """Clean-up removes connected components whose bounding-box diagonal is below this, metres
    (0 keeps all)."""
    decimate_to: NonNegInt = 0
    """Quadric edge-collapse decimation to this many faces; 0 disables it."""


@dataclass(frozen=True)
class RefineConfig(Checked):
    iters: NonNegInt = 1000
    """K: joint iterations over all frames after the SLAM pass (0 passes the slam outputs
    through unchanged); an iteration costs about one mapping iteration of as many rays (README,
    "Defaults, measured", for what more iterations buy)."""
    pixels: PosInt = 2048
    """Rays per iteration, stratified over every frame of the pixel database (pixels / N each,
    at least one)."""
    lr: LearningRates = field(default_factory=lambda: LearningRates(pose=0.0005))
    """Adam learning rates at the first iteration: mapping's, the pose's halved (README,
    "Defaults, measured")."""
    lr_final: Fraction = 0.1
    """The learning rates fall linearly to this fraction of their value at the last iteration."""
    optimise_poses: bool = True
    """Optimise every frame's pose with the map. False refines the map only."""
    anchor_first: bool = False
    """Keep frame 0's pose fixed (True, as mapping does). False (default) lets it move with the
    others: after the SLAM pass the map fixes the world frame, and frame 0 is the one frame the
    map was not fitted to (it is never moved by mapping), so it ends up the trajectory's outlier,
    and a mesh placed in the ground-truth world by the first pose inherits that error (README,
    "Defaults, measured")."""
    eval_pixels: PosInt = 256
    """Stored pixels per frame (the first ones: a random sample) on which the loss before and
    after refinement is measured, with deterministic bin-midpoint samples."""
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    """Save the whole refinement state every ``checkpoint.every`` iterations."""


@dataclass(frozen=True)
class TextureConfig(Checked):
    size: Annotated[int, Range(16)] = 2048
    """Width and height of the square texture atlas, texels."""
    padding: NonNegInt = 4
    """Texels between the charts of the atlas (xatlas), and the seam dilation in texels."""
    max_faces: NonNegInt = 10000
    """Meshes with more faces are decimated (quadric edge collapse) to this many before the UV
    unwrap, whose time grows with the faces (README, "Defaults, measured"). The textured mesh is
    the light deliverable, its texture carries the colour detail; mesh.ply keeps the full
    geometry. 0 keeps every face."""
    mode: Literal["field", "photometric"] = "field"
    """Texel colours: 'field' queries the colour decoder at each texel's surface point;
    'photometric' projects the input frames with the estimated poses (view angle and distance
    weighted, depth tested), with the field's colour where no frame sees the texel."""
    frame_stride: PosInt = 5
    """Photometric mode: project every frame_stride-th frame."""
    depth_tolerance: Pos = 0.03
    """Photometric mode: a frame sees a texel when its depth there is within this many metres of
    the texel's depth."""
    min_cos: Annotated[float, Range(-1.0, 1.0)] = 0.2
    """Photometric mode: frames viewing a texel at a larger angle (cosine below this) are
    ignored."""
    chunk: PosInt = 65536
    """Texels per batched field query."""
    preview_size: Annotated[int, Range(16)] = 512
    """Edge of each panel of the preview PNG, pixels."""


@dataclass(frozen=True)
class Config(Checked):
    seed: int = 0
    """One seed drives every random choice."""
    device: Annotated[str, Pattern(r"cpu|cuda(:[0-9]+)?", "cpu, cuda, cuda:N")] = "cpu"
    """Torch device: cpu, cuda or cuda:N."""
    ingest: IngestConfig = field(default_factory=IngestConfig)
    volume: VolumeConfig = field(default_factory=VolumeConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    triplane: TriplaneConfig = field(default_factory=TriplaneConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    pixeldb: PixelDBConfig = field(default_factory=PixelDBConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    slam: SlamConfig = field(default_factory=SlamConfig)
    health: HealthConfig = field(default_factory=HealthConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    mesh: MeshConfig = field(default_factory=MeshConfig)
    texture: TextureConfig = field(default_factory=TextureConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


# Keys that were renamed: an old key in a recipe, --set or batch file names its new spelling.
RENAMED = {
    "mapping.holdout_every": "mapping.heldout_every",
    "mapping.optimize_poses": "mapping.optimise_poses",
    "refine.optimize_poses": "refine.optimise_poses",
    **{f"{s}.lr_{k}": f"{s}.lr.{k}" for s in ("mapping", "refine")
       for k in ("embed", "plane", "decoder", "pose")},
    **{f"{s}.checkpoint_every": f"{s}.checkpoint.every" for s in ("slam", "refine")},
    **{f"{s}.keep_checkpoints": f"{s}.checkpoint.keep" for s in ("slam", "refine")},
}


def from_dict(data: dict, cls: type = Config) -> Any:
    """Build a Config (or another config dataclass ``cls``) from nested plain data; missing keys
    take the defaults."""
    return build(cls, data or {}, RENAMED)


def to_dict(cfg: Any) -> dict:
    """Nested plain-data form of a config (inverse of :func:`from_dict`)."""
    return asdict(cfg)
