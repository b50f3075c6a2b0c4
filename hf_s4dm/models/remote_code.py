"""Make a checkpoint loadable with `trust_remote_code=True` where `hf_s4dm` is not installed.

transformers' own `custom_object_save` copies a model file and its relative imports as flat `name.py` files;
it cannot follow an import of a sub-package such as `from .ssm import S4Block`, nor one from a parent package
such as `from ..remote_code import RemoteCodeMixin`. This module does the same copy, resolving a sub-package to
its `__init__.py` saved as `ssm.py` and a parent's module to a flat sibling (the copied line then reads
`from .remote_code import ...`), so the flat folder imports exactly as the package does. Only the standard
library is used here: this file is itself copied into checkpoints.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

# `from .name import` / `from ..name import`: group 1 the leading dots, group 2 the module name
_RELATIVE_IMPORT = re.compile(r"^\s*from\s+(\.+)(\w+)\s+import", flags=re.MULTILINE)


def _module_files(entry: Path) -> dict[str, Path]:
    """Flat file name -> source file, for `entry` and everything it imports relatively (recursively)."""
    found: dict[str, Path] = {}
    todo = [(entry.name, entry)]
    while todo:
        flat_name, path = todo.pop()
        if flat_name in found:
            continue
        found[flat_name] = path
        for dots, name in _RELATIVE_IMPORT.findall(path.read_text(encoding="utf-8")):
            folder = path.parents[len(dots) - 1]  # "." = the file's own package, ".." its parent, ...
            sibling, package = folder / f"{name}.py", folder / name / "__init__.py"
            if sibling.exists():
                todo.append((f"{name}.py", sibling))
            elif package.exists():
                todo.append((f"{name}.py", package))
            else:
                raise FileNotFoundError(
                    f"{path}: relative import .{name} resolves to neither {sibling} nor {package}"
                )
    return found


def _one_dot(match: re.Match) -> str:
    """`from ..name import` -> `from .name import`: in the flat folder every module is a sibling."""
    line = match.group(0)
    return line.replace(match.group(1) + match.group(2), "." + match.group(2), 1)


def auto_map(model_cls: type, config_cls: type) -> dict[str, str]:
    """The config.json `auto_map` entries pointing at the flat copies."""
    return {
        "AutoConfig": f"{config_cls.__module__.rsplit('.', 1)[-1]}.{config_cls.__name__}",
        "AutoModel": f"{model_cls.__module__.rsplit('.', 1)[-1]}.{model_cls.__name__}",
    }


def save_remote_code(model_cls: type, config_cls: type, save_directory: str | Path) -> list[Path]:
    """Copy the source files that define `model_cls` and `config_cls` flat into `save_directory`."""
    files: dict[str, Path] = {}
    for cls in (config_cls, model_cls):
        files.update(_module_files(Path(sys.modules[cls.__module__].__file__)))
    out = Path(save_directory)
    written = []
    for flat_name, src in sorted(files.items()):
        dest = out / flat_name
        if src.resolve() != dest.resolve():
            flat = _RELATIVE_IMPORT.sub(_one_dot, src.read_text(encoding="utf-8"))
            dest.write_text(flat, encoding="utf-8")
        written.append(dest)
    return written


class RemoteCodeMixin:
    """Put before `PreTrainedModel` in the bases: `save_pretrained` also writes the source files and `auto_map`."""

    def save_pretrained(self, save_directory, *args, **kwargs):
        self.config.auto_map = auto_map(type(self), type(self.config))
        out = super().save_pretrained(save_directory, *args, **kwargs)
        if kwargs.get("is_main_process", True):
            save_remote_code(type(self), type(self.config), save_directory)
        return out
