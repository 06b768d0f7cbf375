"""Reading servo-loop bags into arrays, with rosbags and, as a cross-check, the ``mcap`` library."""

from __future__ import annotations

import json
import struct
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from rosbags.rosbag2 import Reader, ReaderError
from rosbags.serde import SerdeError

from ..contract import MSGTYPE
from ..errors import BagDamagedError, BagError, ContractError
from .codec import decode_multiarray, get_codec, get_store
from .integrity import REPAIR_HINT, bag_files, check_file, damage_line, rosbag2_metadata
from .metadata import CONFIG_KEY

if TYPE_CHECKING:
    from collections.abc import Iterable
    from typing import Any

    from numpy.typing import NDArray

__all__ = ['BagData', 'TopicSeries', 'read_bag', 'read_messages', 'read_with_mcap', 'verify_bag']


# --------------------------------------------------------------------------
# Reader


@dataclass(frozen=True)
class TopicSeries:
    """Messages of one Float64MultiArray topic.

    Attributes:
        fields: Field names.
        log_time_ns: (N,) int64 log timestamps.
        data: (N, k) float64 values, one column per field.

    """

    fields: tuple[str, ...]
    log_time_ns: NDArray[np.int64]
    data: NDArray[np.float64]

    def __len__(self) -> int:
        """Number of messages."""
        return len(self.log_time_ns)

    def __getitem__(self, name: str) -> NDArray[np.float64]:
        """Column of a field.

        Args:
            name: Field name.

        Returns:
            (N,) float64 array.

        Raises:
            KeyError: Unknown field.

        """
        try:
            return self.data[:, self.fields.index(name)]
        except ValueError:
            msg = f'No field {name!r}; fields are {self.fields}.'
            raise KeyError(msg) from None

    def sorted_by(self, name: str) -> TopicSeries:
        """The same messages ordered by a field (e.g. ``t``) instead of by log time.

        A reliable transport repairs a lost sample by sending it again, so it can be logged
        after newer ones; analysis orders by the time the sample describes.
        """
        order = np.argsort(self[name], kind='stable')
        return TopicSeries(self.fields, self.log_time_ns[order], self.data[order])


@dataclass(frozen=True)
class BagData:
    """Contents of a bag.

    Attributes:
        path: Bag path.
        custom_data: custom_data of the bag metadata.
        config: Parsed run configuration (:data:`CONFIG_KEY`), if present.
        topics: Float64MultiArray topics.
        message_counts: Message count of every topic, of any msgtype.
        msgtypes: Message type of every topic.

    """

    path: Path
    custom_data: dict[str, str]
    config: dict[str, Any] | None
    topics: dict[str, TopicSeries]
    message_counts: dict[str, int]
    msgtypes: dict[str, str]

    def __getitem__(self, topic: str) -> TopicSeries:
        """Series of a topic.

        Args:
            topic: Topic name.

        Returns:
            Series.

        Raises:
            KeyError: Topic not in bag (or filtered out).

        """
        try:
            return self.topics[topic]
        except KeyError:
            msg = f'No Float64MultiArray topic {topic!r}; topics are {sorted(self.topics)}.'
            raise KeyError(msg) from None


def _series(topic: str, stamps: list[int], raws: list[bytes]) -> TopicSeries:
    log_time = np.asarray(stamps, dtype=np.int64)
    if not raws:
        return TopicSeries((), log_time, np.empty((0, 0), dtype=np.float64))
    labels, _ = decode_multiarray(raws[0])
    data = None
    try:
        data = get_codec(labels).decode_many(raws)
    except ContractError:
        pass
    if data is None:
        rows = []
        for i, raw in enumerate(raws):
            row_labels, row = decode_multiarray(raw)
            if row_labels != labels:
                msg = f'{topic}: message {i} has fields {row_labels}, first message {labels}.'
                raise BagError(msg)
            if len(row) != len(labels):
                msg = f'{topic}: message {i} has {len(row)} values for fields {labels}.'
                raise BagError(msg)
            rows.append(row)
        data = np.stack(rows).reshape(len(raws), len(labels))
    return TopicSeries(labels, log_time, data)


def verify_bag(path: Path | str) -> None:
    """Check a bag before it is read for analysis: metadata.yaml, then every MCAP file (:mod:`.integrity`).

    Chunk CRCs, the data-section CRC and the Statistics record are checked; a bag without
    CRCs (written before they were) is checked on its statistics only.

    Args:
        path: Bag directory, or a single .mcap file (a .db3 file is not checked).

    Raises:
        BagError: Path missing or not a bag.
        BagDamagedError: ``metadata.yaml`` missing (a recording that was not closed) or
            unreadable, or an MCAP file damaged, truncated or unfinished; the message says
            what is lost and how to repair it.
    """
    path = Path(path)
    if not path.exists():
        msg = f'{path} does not exist.'
        raise BagError(msg)
    if path.is_dir():
        if not (path / 'metadata.yaml').exists():
            if not any(path.glob('*.mcap')):
                msg = f'{path} is not a rosbag2 directory (no metadata.yaml).'
                raise BagError(msg)
            msg = (f'{path} is not a closed rosbag2 directory (no metadata.yaml, but an .mcap file: probably a '
                   f'recording that was not closed); {REPAIR_HINT.format(path=path)}, or read it with '
                   'read_with_mcap(path, allow_truncated=True).')
            raise BagDamagedError(msg)
        files = bag_files(path, rosbag2_metadata(path))
    else:
        files = [path] if path.suffix == '.mcap' else []
    checks = [check_file(x) for x in files]
    if any(x.damaged for x in checks):
        raise BagDamagedError(damage_line(path, checks))


def read_bag(path: Path | str, *, topics: Iterable[str] | None = None, verify: bool = True) -> BagData:
    """Read a bag written by :class:`BagWriter` or ``ros2 bag record``.

    Only Float64MultiArray topics are decoded; other topics are only counted. The bag is
    checked first (:func:`verify_bag`), and the messages decoded are compared with the
    counts of its metadata: data that is not what was written never passes as a record.

    Args:
        path: Bag directory (or a single .mcap/.db3 file, without custom_data).
        topics: Decode only these topics.
        verify: Check the bag first (:func:`verify_bag`); off only for a bag just checked.

    Returns:
        Bag contents.

    Raises:
        BagError: Path missing, not a bag, or messages not decodable.
        BagDamagedError: The bag is damaged (:func:`verify_bag`), or fewer or more messages
            were read than its metadata counts.

    """
    path = Path(path)
    if verify:
        verify_bag(path)
    elif not path.exists():
        msg = f'{path} does not exist.'
        raise BagError(msg)
    wanted = set(topics) if topics is not None else None
    try:
        with Reader(path) as reader:
            meta = getattr(reader.storage, 'metadata', None)
            custom = dict(getattr(meta, 'custom', None) or {})
            counts: dict[str, int] = defaultdict(int)
            msgtypes: dict[str, str] = {}
            for conn in reader.connections:
                counts[conn.topic] += conn.msgcount
                msgtypes[conn.topic] = conn.msgtype
            selected = [
                x
                for x in reader.connections
                if x.msgtype == MSGTYPE and (wanted is None or x.topic in wanted)
            ]
            stamps: dict[str, list[int]] = {x.topic: [] for x in selected}
            raws: dict[str, list[bytes]] = {x.topic: [] for x in selected}
            if selected:
                for conn, stamp, raw in reader.messages(connections=selected):
                    stamps[conn.topic].append(stamp)
                    raws[conn.topic].append(raw)
    except (ReaderError, OSError, KeyError, ValueError, TypeError, AttributeError) as exc:
        msg = f'Cannot read bag {path}: {exc}; {REPAIR_HINT.format(path=path)} if it is damaged'
        raise BagError(msg) from exc
    differ = {name: (counts[name], len(raws[name])) for name in raws if len(raws[name]) != counts[name]}
    if differ:
        text = ', '.join(f'{name} {want} -> {got}' for name, (want, got) in sorted(differ.items()))
        raise BagDamagedError(damage_line(path, [], [f'its metadata counts other messages than were read ({text})']))

    try:
        series = {name: _series(name, stamps[name], raws[name]) for name in sorted(stamps)}
    except ContractError as exc:
        msg = f'Cannot decode {path}: {exc}'
        raise BagError(msg) from exc
    config = None
    if CONFIG_KEY in custom:
        try:
            config = json.loads(custom[CONFIG_KEY])
        except json.JSONDecodeError as exc:
            msg = f'{path}: custom_data {CONFIG_KEY} is no valid JSON: {exc}'
            raise BagError(msg) from exc
    return BagData(path, custom, config, series, dict(counts), msgtypes)


def read_messages(path: Path | str, topic: str) -> list[tuple[int, Any]]:
    """Every message of one topic of any type the rosbags typestore knows, decoded.

    For the topics :func:`read_bag` only counts (``/diagnostics``, ``/clock``).

    Args:
        path: Bag directory.
        topic: Topic name.

    Returns:
        (log time ns, message object) in log-time order; empty if the bag has no such topic.

    Raises:
        BagError: Not a readable bag, or a message that does not decode.

    """
    store = get_store()
    out: list[tuple[int, Any]] = []
    try:
        with Reader(Path(path)) as reader:
            conns = [c for c in reader.connections if c.topic == topic]
            if conns:
                for conn, stamp, raw in reader.messages(connections=conns):
                    out.append((stamp, store.deserialize_cdr(raw, conn.msgtype)))
    except (ReaderError, OSError, KeyError, ValueError, SerdeError, struct.error) as exc:
        msg = f'Cannot read {topic} of bag {path}: {exc}'
        raise BagError(msg) from exc
    return out


def read_with_mcap(path: Path | str, *, allow_truncated: bool = False) -> dict[str, int]:
    """Decode every message with the ``mcap`` library and count per topic.

    Independent of rosbags, to check bags are readable by other tools.

    Args:
        path: Bag directory or .mcap file.
        allow_truncated: Read linearly and stop at the end of the last complete
            record, for files of a writer that was killed (no summary/footer).

    Returns:
        Topic name -> number of decoded messages.

    Raises:
        BagError: No .mcap file, or a message cannot be read or decoded.

    """
    from mcap.exceptions import EndOfFile, McapError  # noqa: PLC0415 - lazy: mcap only for this cross-check reader
    from mcap.reader import NonSeekingReader, make_reader  # noqa: PLC0415 - lazy: mcap only for this cross-check reader
    from mcap_ros2.decoder import DecoderFactory  # noqa: PLC0415 - lazy: mcap only for this cross-check reader

    path = Path(path)
    files = sorted(path.glob('*.mcap')) if path.is_dir() else [path]
    if not files or not all(x.is_file() for x in files):
        msg = f'No .mcap file in {path}.'
        raise BagError(msg)
    counts: dict[str, int] = defaultdict(int)
    for file in files:
        with file.open('rb') as stream:
            factories = [DecoderFactory()]
            reader = (
                NonSeekingReader(stream, decoder_factories=factories)
                if allow_truncated
                else make_reader(stream, decoder_factories=factories)
            )
            try:
                for _, channel, _, decoded in reader.iter_decoded_messages(log_time_order=False):
                    if decoded is None:  # pragma: no cover - decoders return objects
                        msg = f'{file}: message on {channel.topic} not decoded.'
                        raise BagError(msg)
                    counts[channel.topic] += 1
            except EndOfFile as exc:
                if not allow_truncated:
                    msg = f'{file} ends early (unfinished recording? try allow_truncated=True)'
                    raise BagError(msg) from exc
            except (McapError, ValueError, struct.error) as exc:
                hint = '' if allow_truncated else ' (unfinished recording? try allow_truncated=True)'
                msg = f'Cannot read {file} with the mcap library{hint}: {exc!r}'
                raise BagError(msg) from exc
    return dict(counts)
