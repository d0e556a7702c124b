"""The reproduction harness: the protocol of Tables I/II, the job engine, tables and figures."""
