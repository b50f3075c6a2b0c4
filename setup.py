"""The wheel carries the model card templates: the top-level `model_cards/` (where they are edited, and where the
user's card asks for them) is copied into the built package as `hf_s4dm/model_cards/`, which
`hf_s4dm.hub.card.template_text` reads through `importlib.resources`. Everything else is in pyproject.toml."""

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

TEMPLATES = Path(__file__).resolve().parent / "model_cards"


class BuildPyWithTemplates(build_py):
    def run(self) -> None:
        super().run()
        target = Path(self.build_lib) / "hf_s4dm" / "model_cards"
        target.mkdir(parents=True, exist_ok=True)
        for template in sorted(TEMPLATES.glob("*.md")):
            shutil.copyfile(template, target / template.name)


setup(cmdclass={"build_py": BuildPyWithTemplates})
