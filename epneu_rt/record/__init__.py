"""Recording: the cycle message's fields (``fields``), the shared-memory hand-off from the
loop to the MCAP writer process, and the reader (``recording``)."""
