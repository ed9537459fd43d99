"""The pipeline: PoseAlign's two stages over several prompts at once, the main job with its run folder, and drag.

Public names, grouped:

- The job (``_job.py``, ``_folder.py``, ``_inputs.py``): ``Job``, ``JobResult``, ``JobError``, ``run_job`` — a whole
  run into a folder (resume, checkpoints, the OUT lock, failed prompts, outputs, metrics; a tiny bundle's
  recommended settings applied); ``RECOMMENDED_SETTINGS``, ``resolve_config``; the default job's ``DEFAULT_PROMPTS``, ``DEFAULT_SPECIES``,
  ``DEFAULT_POSE``, ``DEFAULT_FACES``, ``DEFAULT_NEGATIVE_PROMPT``; the folder's
  names ``slugify``, ``prompt_slugs``, ``TOOL``, ``CONFIG``; models and meshes by spec ``load_models``,
  ``load_tiny_spec``, ``load_clip_spec``, ``load_source``.
- Configurations (``_config.py``): ``RunConfig``, ``StageConfig``, ``Stage1Config``, ``Stage2Config``, ``preset``,
  ``PRESETS``, ``GUIDANCES``, ``REGULARIZERS``, ``REPRESENTATIONS``.
- Models and prompts (``_priors.py``, ``_prompts.py``): ``Priors`` (``Priors.from_tiny``), ``load_priors``,
  ``PromptEmbeddings``, ``embed_prompts``, ``blended_clip_text``; blended prompts ``parse_prompt``, ``Blend``,
  ``BlendError``, ``is_blend``, ``blend_table``.
- Stages in memory (``_run.py``, ``_stage.py``): ``run``, ``RunResult``, ``stage1``, ``stage2``, ``stage_key``,
  ``run_stage``, ``StageResult``, ``StageState``, ``initial_state``, ``load_state``, ``save_state``, ``prompt_keys``,
  ``delta_vertices``, ``laplacian_mass_scale``, ``LAPLACIAN_REFERENCE_VERTICES``, ``HISTORY_COLUMNS``, ``PROMPT_AXIS``,
  ``initialize_distributed``; one jitted step as the loop
  runs it (benchmarks time it): ``setup_stage``, ``plan_stage_raster``, ``StageShared``, ``stage_step``.
- Planning (``_plan.py``): ``plan_job``, ``format_plan``, ``write_plan``, ``check_plan_target``, ``PLAN_FILE``, ``ACCELERATORS``, ``Accelerator``, ``EFFICIENCY``,
  ``REFERENCE_MODELS``; ``lower_step`` (a stage's step lowered, not run: abstract models welcome), ``step_inputs``.
- Pictures of a run (``_outputs.py``): ``grid_views``, ``loss_plot``, ``picture_radius``, ``picture_settings``,
  ``render_grid``, ``turntable_gif``; its report page (``_report.py``): ``write_report`` (OUT/index.html, with a 3D
  viewer), ``ReportWarning``, ``REPORT``.
- Sweeps (``_sweep.py``): ``load_grid``, ``make_grid``, ``Grid``, ``GridMesh``, ``GridCell``, ``GridError``, ``cell_id``,
  ``run_sweep``, ``SweepResult``, ``shard_cells``, ``parse_shard``, ``cell_state``, ``collect_sweep``, ``SweepTable``,
  ``SWEEP_ROW_COLUMNS`` — a grid of jobs (meshes × presets × seeds × guidance scales) run cell by cell into one folder
  and collected into one table (``python -m posealign_jax.sweep``).
- Drag (``_drag.py``, ``_drag_picture.py``): ``drag``, ``DragConfig``, ``DragResult``, ``DragError``,
  ``drag_picture``, ``ADAM_LR``, ``ANCHOR_TOLERANCE``, ``HANDLE_TOLERANCE``.
"""

from ._config import (
    GUIDANCES,
    PRESETS,
    REGULARIZERS,
    REPRESENTATIONS,
    RunConfig,
    Stage1Config,
    Stage2Config,
    StageConfig,
    preset,
)
from ._drag import ADAM_LR, ANCHOR_TOLERANCE, HANDLE_TOLERANCE, DragConfig, DragError, DragResult, drag
from ._drag_picture import drag_picture
from ._folder import CONFIG, REPORT, TOOL, prompt_slugs, slugify
from ._inputs import DEFAULT_FACES, DEFAULT_POSE, DEFAULT_SPECIES, JobError, load_clip_spec, load_models, load_source, load_tiny_spec
from ._job import DEFAULT_NEGATIVE_PROMPT, DEFAULT_PROMPTS, RECOMMENDED_SETTINGS, Job, JobResult, resolve_config, run_job
from ._outputs import grid_views, loss_plot, picture_radius, picture_settings, render_grid, turntable_gif
from ._plan import ACCELERATORS, EFFICIENCY, PLAN_FILE, REFERENCE_MODELS, Accelerator, check_plan_target, format_plan, plan_job, write_plan
from ._priors import Priors, PromptEmbeddings, blended_clip_text, embed_prompts, load_priors
from ._prompts import Blend, BlendError, blend_table, is_blend, parse_prompt
from ._report import ReportWarning, write_report
from ._run import RunResult, run, stage1, stage2, stage_key
from ._sweep import ROW_COLUMNS as SWEEP_ROW_COLUMNS
from ._sweep import Grid, GridCell, GridError, GridMesh, SweepResult, SweepTable, cell_id, cell_state, collect_sweep, load_grid, make_grid, parse_shard, run_sweep, shard_cells
from ._stage import (
    HISTORY_COLUMNS,
    LAPLACIAN_REFERENCE_VERTICES,
    PROMPT_AXIS,
    StageResult,
    StageState,
    delta_vertices,
    initial_state,
    initialize_distributed,
    laplacian_mass_scale,
    load_state,
    lower_step,
    step_inputs,
    prompt_keys,
    run_stage,
    save_state,
)
from ._stage import _plan as plan_stage_raster
from ._stage import _setup as setup_stage
from ._stage import _Shared as StageShared
from ._stage import _step as stage_step

__all__ = [
    # the job
    "CONFIG", "DEFAULT_FACES", "DEFAULT_NEGATIVE_PROMPT", "DEFAULT_POSE", "DEFAULT_PROMPTS", "DEFAULT_SPECIES", "RECOMMENDED_SETTINGS", "TOOL", "Job", "JobError", "JobResult", "load_clip_spec",
    "load_models", "load_source", "load_tiny_spec", "prompt_slugs", "resolve_config", "run_job", "slugify",
    # configurations
    "GUIDANCES", "PRESETS", "REGULARIZERS", "REPRESENTATIONS", "RunConfig", "Stage1Config", "Stage2Config",
    "StageConfig", "preset",
    # models and prompts
    "Priors", "PromptEmbeddings", "blended_clip_text", "embed_prompts", "load_priors",
    "Blend", "BlendError", "blend_table", "is_blend", "parse_prompt",
    # stages in memory
    "HISTORY_COLUMNS", "LAPLACIAN_REFERENCE_VERTICES", "PROMPT_AXIS", "RunResult", "StageResult", "StageState",
    "delta_vertices", "initial_state", "initialize_distributed", "laplacian_mass_scale", "load_state", "prompt_keys",
    "run", "run_stage", "save_state", "stage1", "stage2",
    "stage_key", "StageShared", "plan_stage_raster", "setup_stage", "stage_step",
    # planning
    "ACCELERATORS", "Accelerator", "EFFICIENCY", "PLAN_FILE", "REFERENCE_MODELS", "check_plan_target", "format_plan", "lower_step",
    "plan_job", "step_inputs",
    "write_plan",
    # pictures
    "grid_views", "loss_plot", "picture_radius", "picture_settings", "render_grid", "turntable_gif",
    "REPORT", "ReportWarning", "write_report",
    # sweeps
    "Grid", "GridCell", "GridError", "GridMesh", "SWEEP_ROW_COLUMNS", "SweepResult", "SweepTable", "cell_id", "cell_state",
    "collect_sweep", "load_grid", "make_grid", "parse_shard", "run_sweep", "shard_cells",
    # drag
    "ADAM_LR", "ANCHOR_TOLERANCE", "HANDLE_TOLERANCE", "DragConfig", "DragError", "DragResult", "drag", "drag_picture",
]
