"""
Evaluation and reports: scoring forecasters on bags, the paper's studies, benchmarks.

``scoring`` drives the run time's ``LiveForecaster`` with a bag's samples (as the node does)
beside the in-situ ARX and persistence; ``recording`` reads what a live node published;
``studies`` / ``study_run`` / ``report`` rerun and write the paper's Tables 4-6;
``interval_report`` / ``probability_score`` / ``score_report`` judge the band and the
probabilities; ``benchmarks`` / ``bench_report`` measure speed and write docs/benchmarks.md.
It sits above both the run time and training, and under the tools and ``roll_forecaster.ros``.
"""
