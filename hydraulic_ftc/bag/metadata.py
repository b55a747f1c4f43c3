"""Reading a rosbag2 bag's ``metadata.yaml`` with libyaml (rosbags' ruamel parse costs ~0.1 s a bag)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from hydraulic_ftc.bag.errors import CorruptBagError, NotABagError

RECOVER_HINT = "if it is a recording that did not close, 'hydraulic-ftc bag recover' may rebuild it"


def read_metadata(bag: Path) -> dict[str, Any]:
    """``rosbag2_bagfile_information`` of ``bag/metadata.yaml``.

    Raises
    ------
    NotABagError
        No ``metadata.yaml``.
    CorruptBagError
        It is not a rosbag2 metadata file.
    """
    meta = bag / "metadata.yaml"
    if not meta.is_file():
        raise NotABagError(bag, f"it has no metadata.yaml ({RECOVER_HINT})")
    try:
        doc = yaml.load(meta.read_text(), Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
        info = doc["rosbag2_bagfile_information"]
        if not isinstance(info, dict):
            raise TypeError("rosbag2_bagfile_information is not a mapping")
    except (OSError, yaml.YAMLError, KeyError, TypeError) as exc:
        raise CorruptBagError(f"bag '{bag}': metadata.yaml is not rosbag2 metadata ({exc})") from exc
    return info


def message_counts(bag: Path) -> dict[str, int]:
    """Topic -> messages, as ``metadata.yaml`` counts them (summed over connections of one topic).

    Raises
    ------
    NotABagError, CorruptBagError
        As :func:`read_metadata`, or a topic entry without name or count.
    """
    counts: dict[str, int] = {}
    try:
        for entry in read_metadata(bag).get("topics_with_message_count") or []:
            topic = str(entry["topic_metadata"]["name"])
            counts[topic] = counts.get(topic, 0) + int(entry["message_count"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CorruptBagError(f"bag '{bag}': metadata.yaml lists a topic without name or count ({exc})") from exc
    return counts
