"""The toolkit's one error hierarchy.

An `AdaptacError` is an expected failure (a bad option, a bad config, a damaged file, an unplugged device): its
message names the problem and the fix, and the CLI prints it as one `error: ...` line, without a traceback. Each
package's errors derive from it (keeping their builtin base, e.g. ValueError, for callers that catch those).
"""

from __future__ import annotations


class AdaptacError(Exception):
    """An expected failure whose message says what is wrong and what to do."""


class UsageError(AdaptacError, ValueError):
    """A command-line option or a combination of options that cannot work."""
