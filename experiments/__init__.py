"""Studies and benchmarks: thin scripts that read a config, call the libraries, write results."""
