"""Storage: everything uges writes or reads on disk goes through this package.

* ``atomic``: atomic writes (a file or a folder appears complete or not at all),
  the folder lock of a long-running writer, ``--force`` removal inside the run
  directory, a file's sha256.
* ``space``: disk reservation before HDF5 writes, and one-line errors for a full,
  read-only or forbidden destination.
* ``temps``: temporary names that carry their writer, and the removal of those
  whose writer died.
* ``textfiles``: reading JSON, JSONL and text files, checked for type and
  encoding, with one-line errors; rewriting a log up to a step.
* ``run_paths``: paths a run records about itself, relative to the run directory.
* ``checkpoints``: reading torch files safely (``weights_only``) with one-line
  errors, and writing them atomically.
* ``names``: the rule for names that become paths, so none can lead outside its folder.
* ``shared``: the token file that proves a worker on another machine sees the run directory.

The names below are the package's public API; each lives in one module and is
imported from there or from here.
"""

from uges_cli.storage.atomic import (
    FOLDER_LOCK,
    atomic_dir,
    atomic_save,
    atomic_write_json,
    atomic_write_text,
    exclusive_folder,
    file_sha256,
    folder_in_use,
    refuse_existing,
    safe_rmtree,
    to_json,
)
from uges_cli.storage.checkpoints import (
    RESTART_HINT,
    TRAIN_KEYS,
    CheckpointError,
    atomic_torch_save,
    describe_file,
    load_checkpoint,
    torch_load,
)
from uges_cli.storage.names import MAX_NAME, NAME_RULE, check_name, name_problem, safe_child
from uges_cli.storage.run_paths import relativize, resolve_in_run, run_relative
from uges_cli.storage.shared import check_token, storage_token
from uges_cli.storage.space import (
    WRITE_FAILURES,
    disk_error,
    free_bytes,
    guard_writes,
    hdf5_room,
    release_reserve,
    reserve_space,
    write_failure,
)
from uges_cli.storage.temps import clean_stale_temps
from uges_cli.storage.textfiles import (
    UnreadableFile,
    check_fields,
    json_type,
    keep_jsonl_records,
    read_json,
    read_json_object,
    read_jsonl,
    read_text,
)

__all__ = [
    # atomic
    "FOLDER_LOCK",
    "atomic_dir",
    "atomic_save",
    "atomic_write_json",
    "atomic_write_text",
    "exclusive_folder",
    "file_sha256",
    "folder_in_use",
    "refuse_existing",
    "safe_rmtree",
    "to_json",
    # checkpoints
    "RESTART_HINT",
    "TRAIN_KEYS",
    "CheckpointError",
    "atomic_torch_save",
    "describe_file",
    "load_checkpoint",
    "torch_load",
    # names
    "MAX_NAME",
    "NAME_RULE",
    "check_name",
    "name_problem",
    "safe_child",
    # space
    "WRITE_FAILURES",
    "disk_error",
    "free_bytes",
    "guard_writes",
    "hdf5_room",
    "release_reserve",
    "reserve_space",
    "write_failure",
    # run_paths
    "relativize",
    "resolve_in_run",
    "run_relative",
    # shared
    "check_token",
    "storage_token",
    # temps
    "clean_stale_temps",
    # textfiles
    "UnreadableFile",
    "check_fields",
    "json_type",
    "keep_jsonl_records",
    "read_json",
    "read_json_object",
    "read_jsonl",
    "read_text",
]
