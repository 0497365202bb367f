"""The audit's integrity findings: the hash chain, what follows a break, holes in the
sequence numbers and the gap records declaring them.
"""

from __future__ import annotations

from collections.abc import Sequence

import msgspec
import numpy as np
from roverguard.audit.reading import _Decoded, _FileMeta, _Findings
from roverguard.schemas.audit import (
    ChainReport,
    GapReport,
)
from roverguard.schemas.log import (
    CHAIN_KEYED,
)


def _chain_report(
    files: Sequence[_FileMeta], key: bytes | None, findings: _Findings
) -> ChainReport:
    from roverguard.decisionlog.chain import DecisionLogError
    from roverguard.decisionlog.reading import verify_runs

    keyed = any(meta.chain == CHAIN_KEYED for meta in files)
    first = str(files[0].path)
    unusable = [meta for meta in files if meta.torn or meta.error]
    if unusable:
        reason = f"{unusable[0].path}: file is torn or unreadable; chain not checked"
        findings.add("chain", str(unusable[0].path), reason)
        return ChainReport(
            status="unverified", keyed=keyed, key_given=key is not None, reason=reason
        )
    if keyed and key is None:
        reason = "the log's chain is keyed: pass --key-file to verify it"
        findings.add("chain", first, reason)
        return ChainReport(status="unverified", keyed=keyed, key_given=False, reason=reason)
    try:
        broken, ends = verify_runs([meta.path for meta in files], hmac_key=key)
    except DecisionLogError as exc:
        findings.add("chain", first, str(exc))
        return ChainReport(
            status="unverified", keyed=keyed, key_given=key is not None, reason=str(exc)
        )
    if broken is None:
        chained = all(end.metadata_chained for end in ends)
        if not chained:
            findings.add(
                "metadata-unchained",
                first,
                "metadata not chained: the run has no start record holding the hashes of its "
                "metadata and attachments (a log from before start records), so its config "
                "and plan attachment are unverified (the /plan records still vouch for the plan)",
            )
        return ChainReport(
            status="intact",
            keyed=keyed,
            key_given=key is not None,
            closed=all(end.closed for end in ends),
            metadata_chained=chained,
        )
    following, consistent, breaks = _after_break(files, broken.file, broken.position, key)
    message = (
        f"{broken}; {following} records follow, {consistent} of them chain onto their "
        f"stored predecessor"
        + (f", further breaks at seq {', '.join(map(str, breaks))}" if breaks else "")
    )
    if not keyed:
        message += " (unkeyed chain)"
    findings.add("chain", broken.file, message, broken.seq)
    return ChainReport(
        status="broken",
        keyed=keyed,
        key_given=key is not None,
        break_seq=broken.seq,
        break_topic=broken.topic,
        break_file=broken.file,
        break_position=broken.position,
        reason=broken.reason,
        following_records=following,
        following_consistent=consistent,
        following_breaks=breaks,
    )


def _after_break(
    files: Sequence[_FileMeta], file: str, position: int, key: bytes | None
) -> tuple[int, int, list[int]]:
    """What follows the first broken link: records after it, how many chain onto the
    link stored in their predecessor (so an isolated alteration shows as one break),
    and the seqs of the first further breaks."""
    from mcap.records import Channel, DataEnd, Message
    from mcap.stream_reader import StreamReader
    from roverguard.decisionlog.chain import chain_link
    from roverguard.schemas.log import Envelope

    decoder = msgspec.json.Decoder(Envelope[msgspec.Raw])
    secret = key or b""
    started = False
    previous: bytes | None = None
    following = consistent = 0
    breaks: list[int] = []
    for meta in files:
        if not started and str(meta.path) != file:
            continue
        channels: dict[int, str] = {}
        index = -1
        with open(meta.path, "rb") as f:
            for record in StreamReader(f, validate_crcs=False).records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, DataEnd):
                    break
                elif isinstance(record, Message):
                    index += 1
                    if not started:
                        if index < position:
                            continue
                        started = True
                    try:
                        env = decoder.decode(record.data)
                        stored = bytes.fromhex(env.link)
                    except (msgspec.DecodeError, ValueError):
                        previous = None
                        continue
                    if previous is not None:
                        following += 1
                        topic = channels.get(record.channel_id, "")
                        link = chain_link(
                            previous, env.seq, record.log_time, topic, bytes(env.record), secret
                        )
                        if link == stored:
                            consistent += 1
                        elif len(breaks) < 10:
                            breaks.append(env.seq)
                    previous = stored
    return following, consistent, breaks


def _gap_report(files: Sequence[_FileMeta], decoded: _Decoded, findings: _Findings) -> GapReport:
    seqs = np.unique(np.asarray(decoded.seqs, dtype=np.int64))
    holes: list[tuple[int, int]] = []
    if len(seqs):
        if files[0].file_index == 0 and seqs[0] > 0:
            holes.append((0, int(seqs[0]) - 1))
        jumps = np.flatnonzero(np.diff(seqs) > 1)
        holes.extend((int(seqs[j]) + 1, int(seqs[j + 1]) - 1) for j in jumps)
    declared = sorted({tuple(r) for gap in decoded.gaps for r in gap.missing})
    declared_pairs = [(int(a), int(b)) for a, b in declared]

    def covered(hole: tuple[int, int]) -> bool:
        return any(a <= hole[0] and hole[1] <= b for a, b in declared_pairs)

    undeclared = [hole for hole in holes if not covered(hole)]
    first = str(files[0].path)
    for a, b in holes:
        status = "declared by a gap record" if covered((a, b)) else "NOT declared by any gap record"
        findings.add("gap", first, f"seqs {a}..{b} missing ({b - a + 1} records), {status}", a)
    for gap in decoded.gaps:
        if not holes:
            findings.add(
                "gap", first, f"gap record declares {gap.count} dropped records {gap.missing}"
            )
    indexes = [meta.file_index for meta in files]
    expected = set(range(0, max(indexes) + 1))
    for missing in sorted(expected - set(indexes)):
        findings.add(
            "missing-file",
            first,
            f"rotated file {missing} of run {files[0].run_id} is not among the files given",
        )
    return GapReport(
        holes=holes,
        declared=declared_pairs,
        undeclared=undeclared,
        gap_records=len(decoded.gaps),
        missing=sum(b - a + 1 for a, b in holes),
    )
