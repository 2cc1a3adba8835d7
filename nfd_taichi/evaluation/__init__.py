"""Evaluations: the closed-loop episode and its record (``episode``), seed splits
(``seeds``), the rollout runner (``rollout``), the sample-budget sweep (``sweep``),
prediction accuracy (``prediction``), the perceived field's accuracy (``perception``), the
JSONL result store (``store``), statistics (``summary``), markdown tables (``render``), the
rollout report (``report``) and episode pictures (``media``)."""
