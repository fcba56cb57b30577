"""The conformance kit (FMUs with exact reference results in the FMI Cross-Check layout) and its checker."""
