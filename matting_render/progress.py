"""Every progress bar of both packages: tqdm, shown unless the caller turns it off (--quiet) or TQDM_DISABLE=1 is set.
tqdm reads TQDM_* variables only for arguments not passed, so an explicit disable=False would override it."""
from __future__ import annotations


def bar(iterable=None, enabled: bool = True, **kw):
    """tqdm(iterable, **kw); `enabled` False: no bar (TQDM_DISABLE=1 also turns it off)."""
    from tqdm import tqdm

    if not enabled:
        kw["disable"] = True
    return tqdm(iterable, **kw)
