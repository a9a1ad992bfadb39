"""The record's contract, checked with independent readers: every message of every
topic fits the JSON Schema its own MCAP carries (the Python `jsonschema` package), and
log times never go back, the run's end last."""

import json

from jsonschema import Draft202012Validator
from mcap.reader import make_reader


def check_record(path):
    """Validates every message of the MCAP at `path`; returns the count per topic."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        validators = {}
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json", channel
            document = json.loads(schema.data)
            Draft202012Validator.check_schema(document)
            assert document["title"] == schema.name, (schema.name, document.get("title"))
            validators[channel.topic] = Draft202012Validator(document)
        counts, errors, times = {}, [], []
        for _, channel, message in reader.iter_messages(log_time_order=False):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            times.append((message.log_time, channel.topic))
            for e in validators[channel.topic].iter_errors(json.loads(message.data)):
                errors.append(f"{channel.topic} #{counts[channel.topic]}: {e.message} at {list(e.absolute_path)}")
    assert not errors, f"{len(errors)} messages do not fit their schema:\n" + "\n".join(errors[:20])
    back = [(a, b) for a, b in zip(times, times[1:]) if b[0] < a[0]]
    assert not back, f"log times go back: {back[:5]}"
    if "/run/end" in counts:
        assert counts["/run/end"] == 1 and times[-1][1] == "/run/end", times[-3:]
    return counts
