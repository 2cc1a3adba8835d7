"""Evaluations: the closed-loop episode and its record (``episode``), seed splits
(``seeds``), what a rollout evaluation runs and how its trials are keyed
(``rollout_config``), the rollout runner (``rollout``), the sample-budget sweep (``sweep``),
prediction accuracy (``prediction``) and its training-set size sweep (``size_sweep``), the
perceived field's accuracy (``perception``), the JSONL result store (``store``), statistics
(``summary``), markdown tables (``render``), the rollout report (``report``) and episode
pictures (``media``)."""
