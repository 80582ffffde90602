"""Batch sweeps: a TOML definition -> rows -> chunks of one compiled, vmapped rollout each.

Split by concern: :mod:`.definition` (the schema, its validation, the frozen
:class:`SweepDefinition`), :mod:`.rows` (rows and their stacked scenarios) and :mod:`.run`
(execution, local or Dask, the Parquet/manifest storage and its checks) and :mod:`.timing`
(what each compiled shape cost on this machine, for the dry run).
"""

from .definition import BASE_KEYS as BASE_KEYS
from .definition import Axis as Axis
from .definition import RunSettings as RunSettings
from .definition import SweepDefinition as SweepDefinition
from .definition import load_definition as load_definition
from .definition import read_params as read_params
from .definition import read_toml as read_toml
from .keys import PARAM_KEYS as PARAM_KEYS
from .rows import build_rows as build_rows
from .rows import plan_chunks as plan_chunks
from .rows import rows_scenario as rows_scenario
from .run import METRICS as METRICS
from .run import chunk_meta as chunk_meta
from .run import dry_run as dry_run
from .run import load_results as load_results
from .run import rerun_row as rerun_row
from .run import run_chunk as run_chunk
from .run import run_sweep as run_sweep
from .run import summarize as summarize
