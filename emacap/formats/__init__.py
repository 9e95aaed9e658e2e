"""File formats: AG50x .pos/.amp, WAV, trials, mview .mat, EST tracks, NDI Wave TSV."""
