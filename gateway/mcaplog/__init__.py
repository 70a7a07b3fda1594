"""The MCAP log: format helpers, the chunk writer, the Bus sink that rolls fsynced segments,
the reader of sealed and torn segments, repair, retention and the path layout."""
