"""The JSON Schema of every daemon message, generated from the models: docs/schema/daemon.json.

python -m aoctl.daemon.schema docs/schema/daemon.json     # after changing a message model
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from .jobs import JobInfo
from .messages import COMMANDS, CONTROLLING, SCHEMA_VERSION, Reply
from .results import JOB_RESULTS, RESULTS, result_schema
from .topics import TOPIC_MODELS


def document() -> dict:
    return {
        "schema_version": SCHEMA_VERSION,
        "requests": {
            cmd: {**model.model_json_schema(by_alias=True), "x-moves-mirror": cmd in CONTROLLING}
            for cmd, model in COMMANDS.items()
        },
        "reply": Reply.model_json_schema(),
        "results": {cmd: result_schema(cmd) for cmd in RESULTS},
        "job_results": {kind: model.model_json_schema(by_alias=True) for kind, model in JOB_RESULTS.items()},
        "job": JobInfo.model_json_schema(),
        "telemetry": {topic: model.model_json_schema() for topic, model in TOPIC_MODELS.items()},
    }


def render() -> str:
    return json.dumps(document(), indent=1, sort_keys=True) + "\n"


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python -m aoctl.daemon.schema OUT.json", file=sys.stderr)
        return 2
    Path(argv[0]).parent.mkdir(parents=True, exist_ok=True)
    Path(argv[0]).write_text(render())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
