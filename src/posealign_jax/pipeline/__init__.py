"""posealign_jax.pipeline"""

from ._drag import DragConfig, DragError, DragResult, drag

__all__ = ["DragConfig", "DragError", "DragResult", "drag"]

# Stage I / Stage II, multi-prompt (vmap) and sharded runs (see _config.py, _priors.py, _stage.py, _run.py).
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
from ._priors import Priors, PromptEmbeddings, embed_prompts, load_priors
from ._run import RunResult, run, stage1, stage2, stage_key
from ._stage import (
    HISTORY_COLUMNS,
    LAPLACIAN_REFERENCE_VERTICES,
    PROMPT_AXIS,
    StageResult,
    StageState,
    initial_state,
    initialize_distributed,
    laplacian_mass_scale,
    load_state,
    prompt_keys,
    run_stage,
    save_state,
)

__all__ += [
    "GUIDANCES",
    "HISTORY_COLUMNS",
    "LAPLACIAN_REFERENCE_VERTICES",
    "PRESETS",
    "PROMPT_AXIS",
    "REGULARIZERS",
    "REPRESENTATIONS",
    "Priors",
    "PromptEmbeddings",
    "RunConfig",
    "RunResult",
    "Stage1Config",
    "Stage2Config",
    "StageConfig",
    "StageResult",
    "StageState",
    "embed_prompts",
    "initial_state",
    "initialize_distributed",
    "laplacian_mass_scale",
    "load_priors",
    "load_state",
    "preset",
    "prompt_keys",
    "run",
    "run_stage",
    "save_state",
    "stage1",
    "stage2",
    "stage_key",
]

# Pictures of a run (see _outputs.py): the render grid, the turntable GIF and the loss curves, drawn with PIL.
from ._outputs import grid_views, loss_plot, picture_radius, picture_settings, render_grid, turntable_gif

__all__ += ["grid_views", "loss_plot", "picture_radius", "picture_settings", "render_grid", "turntable_gif"]
