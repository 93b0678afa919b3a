"""Reader/writer errors; part of the project's error tree (CONVENTIONS §4)."""
from __future__ import annotations

from stsoslam_offline.errors import StsoslamError


class FormatError(StsoslamError):
    """A log file is malformed. The message names the file and line / offset / message index."""
