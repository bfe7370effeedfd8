"""What a recording says about the run that made it, stored in every file.

An audit years later must be able to tell which software, configuration, recipe
table and calibration produced each file without anything but the file, so
every split file repeats it as an MCAP metadata record (`cellctl.run`).

It also names the file's format version (`format_version`), so a reader knows which
shapes the messages have: `FORMAT_VERSIONS` says what each version holds (the table in
docs/audits.md says the same), and the decode of an older version's messages brings them
to today's types in one place (cellctl.record.payloads.codecs_for).
"""

from __future__ import annotations

import hashlib
import json
import socket
import tomllib
from dataclasses import dataclass
from typing import Any

from cellctl import __version__
from cellctl.config import CellConfig, ConfigError, parse_config

#: what each recording format version holds; a new version is one line here (and its
#: row in docs/audits.md, and its upgrade steps in payloads._UPGRADES when a shape changed)
FORMAT_VERSIONS: dict[int, str] = {
    1: "every file without format_version (before issue 13): the topics of docs/audits.md; "
       "solutions up to issue 10 without used_frames and with rejected frames as text",
    2: "format_version 2: typed payloads, /cell/recipes, the summary's unrecorded_cycles, "
       "solutions with used_frames and rejected frames as {frame, reason}, PING/PONG as "
       "/robot/link summaries, the hash chain (the summary's chain field, chain metadata), "
       "the closed loop's /closed_loop/* topics and the summary's closed_loop field",
    3: "format_version 3: a solution holds the casting's measurement once, as `casting` "
       "(its pose T_C_V and the fit: labels, residuals, rms, frames used and rejected), "
       "beside the motion, oat and rpy, where versions 1 and 2 repeated the fit's fields "
       "at its top level",
}
#: the version this cellctl writes
FORMAT_VERSION = max(FORMAT_VERSIONS)

_FIELDS = ("software_version", "config_text", "config_sha256", "recipes_sha256", "host",
           "recipes_json")


def sha256_hex(data: str | bytes) -> str:
    raw = data.encode() if isinstance(data, str) else data
    return hashlib.sha256(raw).hexdigest()


def format_version(data: dict[str, str]) -> int:
    """The format version a `cellctl.run` record names (1 without the field); ValueError
    when it is not a version this cellctl knows (a newer cellctl wrote the file)."""
    text = data.get("format_version")
    if text is None:
        return 1
    try:
        version = int(text)
    except ValueError:
        raise ValueError(f"run metadata key format_version is {text!r}, not a number") from None
    if version not in FORMAT_VERSIONS:
        raise ValueError(f"recording format version {version} is not one this cellctl reads "
                         f"(versions {min(FORMAT_VERSIONS)} to {FORMAT_VERSION}): a newer "
                         "cellctl wrote it")
    return version


@dataclass(frozen=True)
class RunMetadata:
    software_version: str
    config_text: str
    config_sha256: str
    recipes_sha256: str
    host: str
    calibration: dict[str, Any] | None
    #: the recipe table as loaded (CellConfig.recipes_json(), hashed by recipes_sha256), so a
    #: replay has the recipes even when they came from a CSV file next to the config
    recipes_json: str = ""
    #: the recording format (FORMAT_VERSIONS); a file without the field is version 1
    format_version: int = FORMAT_VERSION

    @classmethod
    def for_run(cls, config_text: str, recipes_json: str = "",
                calibration: dict[str, Any] | None = None) -> RunMetadata:
        """This process's metadata: `recipes_json` is CellConfig.recipes_json() (whose sha256
        is CellConfig.recipes_sha256), `calibration` a Calibration.to_dict() or None."""
        return cls(
            software_version=__version__,
            config_text=config_text,
            config_sha256=sha256_hex(config_text),
            recipes_sha256=sha256_hex(recipes_json),
            host=socket.gethostname(),
            calibration=calibration,
            recipes_json=recipes_json,
        )

    def to_mcap(self) -> dict[str, str]:
        """As the string map of an MCAP metadata record."""
        data = {name: str(getattr(self, name)) for name in _FIELDS}
        data["calibration"] = "" if self.calibration is None else json.dumps(self.calibration)
        data["format_version"] = str(self.format_version)
        return data

    @classmethod
    def from_mcap(cls, data: dict[str, str]) -> RunMetadata:
        """Back from a metadata record; raises ValueError naming a missing or broken key."""
        missing = [name for name in (*_FIELDS[:-1], "calibration") if name not in data]
        if missing:
            raise ValueError(f"run metadata lacks {', '.join(missing)}")
        try:
            calibration = json.loads(data["calibration"]) if data["calibration"] else None
        except json.JSONDecodeError as err:
            raise ValueError(f"run metadata key calibration is not JSON: {err}") from None
        return cls(calibration=calibration, format_version=format_version(data),
                   **{name: data.get(name, "") for name in _FIELDS})

    def problems(self) -> list[str]:
        """Hash mismatches: a record whose text no longer matches its hash was altered."""
        found = []
        if sha256_hex(self.config_text) != self.config_sha256:
            found.append("config_text does not match config_sha256")
        if self.recipes_json and sha256_hex(self.recipes_json) != self.recipes_sha256:
            found.append("recipes_json does not match recipes_sha256")
        return found

    def config(self) -> CellConfig:
        """The config the run used, rebuilt from the recorded text and recipe table.

        Raises ConfigError (naming the recording's metadata) when it does not parse.
        """
        source = "recorded config"
        try:
            raw: dict[str, Any] = tomllib.loads(self.config_text)
        except tomllib.TOMLDecodeError:
            try:  # a config built in code is recorded as its canonical JSON
                raw = json.loads(self.config_text)
            except json.JSONDecodeError as err:
                raise ConfigError(source, [f"neither TOML nor JSON: {err}"]) from None
        if self.recipes_json:
            raw.pop("recipes_csv", None)
            try:
                raw["recipes"] = json.loads(self.recipes_json)
            except json.JSONDecodeError as err:
                raise ConfigError(source, [f"recipes_json is not JSON: {err}"]) from None
        elif "recipes_csv" in raw:
            raise ConfigError(source, ["recipes came from a CSV file that was not recorded"])
        return parse_config(raw, source)
