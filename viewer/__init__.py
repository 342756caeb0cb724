"""Review and curate episodes: Rerun visualisation (`viewer.episode_log`, `viewer.view`) and the SQLite curation index
(`viewer.index`, quality checks in `viewer.quality`, HTML report in `viewer.report`).

The viewer reads episodes only through `adaptac_collect.contract.reader`; it writes only curation data (the index at
the dataset root) and Rerun output.
"""
