"""open_storage: one worker per SQLite file, journal files for several, and an explained refusal of a bare path."""

from __future__ import annotations

import optuna
import pytest

from bev360.study import open_storage


def test_sqlite_refuses_several_workers_and_unknown_urls_are_explained(tmp_path):
    with pytest.raises(ValueError, match="journal:"):
        open_storage(f"sqlite:///{tmp_path}/s.db", workers=2)
    with pytest.raises(ValueError, match="not a storage URL"):
        open_storage("study.db")
    assert isinstance(
        open_storage(f"journal:{tmp_path}/j.journal", workers=2), optuna.storages.JournalStorage
    )
