"""docs/protocol.md's and docs/files.md's tables are the schemas': generated from the source, never edited by hand."""

from __future__ import annotations

import importlib
import inspect
import pkgutil

import armctl.shared.messages
from armctl.shared import codec
from armctl.shared.config import ArmFile
from armctl.shared.recording import GoalLine, HeaderLine, OutcomeLine, StateLine
from armctl.shared.teach import WaypointFile
from tools.protocol_doc import DOC, FILES_DOC, TOML, documented, render


def test_the_committed_doc_is_what_the_schemas_generate() -> None:
    text = DOC.read_text(encoding="utf-8")
    assert render(text) == text, "docs/protocol.md differs from the schemas: run python -m tools.protocol_doc"


def test_every_schema_is_in_the_doc() -> None:
    names = [f"armctl.shared.messages.{m.name}" for m in pkgutil.iter_modules(armctl.shared.messages.__path__)]
    modules = [codec, *(importlib.import_module(name) for name in names)]
    schemas = {
        cls
        for module in modules
        for _, cls in inspect.getmembers(module, inspect.isclass)
        if issubclass(cls, codec.Message) and cls is not codec.Message and cls.__module__ == module.__name__
    }
    missing = sorted(cls.__name__ for cls in schemas - documented(DOC.read_text(encoding="utf-8")))
    assert not missing, f"schemas docs/protocol.md does not show: {missing}"


def test_the_committed_files_doc_is_what_the_file_schemas_generate() -> None:
    text = FILES_DOC.read_text(encoding="utf-8")
    assert render(text, TOML) == text, "docs/files.md differs from the schemas: run python -m tools.protocol_doc"


def test_the_files_doc_shows_the_arm_file_the_waypoint_file_and_a_recording() -> None:
    shown = documented(FILES_DOC.read_text(encoding="utf-8"))
    missing = sorted(
        cls.__name__ for cls in {ArmFile, WaypointFile, HeaderLine, StateLine, GoalLine, OutcomeLine} - shown
    )
    assert not missing, f"schemas docs/files.md does not show: {missing}"
