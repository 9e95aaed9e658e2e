"""Export: training corpora and interchange formats."""
