"""``roverguard audit``: re-verify a decision log after the fact, independently of the
code that wrote it (docs/model.md throughout).

The audit imports nothing from the engine, the runtime or the model's transcription
(``engine``, ``runtime``, ``model``, ``monitor``, ``evaluate``, ``admissible``): an auditor
must not share the audited code's mistakes. What it uses is its own: the controller
monitor KeYmaera X derived (ModelPlex, ``audit_kyx``), its own sound evaluators
(``audit_interval``), its own box reconstruction (``audit_box``), plan-progress replay
(``audit_progress``) and fallback derivation (``audit_commands``); from the rest of the
package only the schemas, the plan parser and the log reader.

For every log (or every run of a fleet, rotated files grouped by run id):

* Integrity: every file a whole MCAP file (a torn one is named with the
  ``roverguard recover FILE`` command); holes in the sequence numbers and the gap
  records declaring them; the hash chain (``verify_runs``, keyed when a key is given),
  with the first broken link and what follows it; whether the run's metadata (its
  config) and attachments (its plan) are chained by its start record ("metadata not
  chained" for logs from before start records).
* Config: the engine's rules the audit applies (ages, skew bound, actuation bound,
  policy, speed cap) are the run's config; every decision's params must be its params.
* Plan progress (docs/model.md "Plans"): replayed from the logged states; every state where
  the engine's recorded progress departs from the replay is a "progress" finding, and
  each decision is judged against the replayed current waypoint.
* Re-verification (docs/model.md "Controller monitor", "Arithmetic"): every accepted command
  (as sent, after any speed cap) and every projected fallback must pass ModelPlex's
  controller monitor on the box the logged inputs imply toward the replayed current
  waypoint (``audit_box.implied_box``: frame transform and sensing error, aged for the
  clock-skew bound, stamp error and actuation bound, widened for the motion the plant
  allows); failing is an *unsound accept*, undecided is "undecided", not a pass. A
  logged box narrower than the implied one is an "input-mismatch" (the engine
  under-widened). Decisions the monitor rejected are recomputed on their logged box.
* Commands (docs/model.md "Fallback", the execution contract): every field an actuator
  reads (k, a, v_basis, v_target, decided_ns, valid_until_ns, valid_until_wall_ns,
  waypoint) is the accepted setpoint's (or its capped form) or the fallback the model
  prescribes at that time, recomputed (``audit_commands``). A fallback that cannot be
  recomputed (no usable plan) was still sent: "unchecked-command", which fails too.
* Timing (docs/model.md "Plant", t <= T): decision intervals longer than T, setpoint and
  state ages, watchdog fallbacks, clocks going backwards or disagreeing.
* Statistics in the shape of the paper's Table II.
"""
