"""The verified core (docs/model.md): the model written once (``model``), its
expression trees (``expr``), every evaluator (``evaluate``, ``evaluate_numpy``), sound
arithmetic (``arith``), the checks the gateway runs (``checks``), admissible
accelerations (``admissible``), frames (``frames``) and the prediction of the state
along the decisions in force (``predict``). It imports nothing of roverguard's but the
schemas."""
