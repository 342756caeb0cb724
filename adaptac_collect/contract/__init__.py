"""The episode contract: one MCAP file per episode (schemas, codecs, the crash-safe writer, the reader with time
alignment, repair, the summary `info` prints, and the narrow read of the curation index)."""
