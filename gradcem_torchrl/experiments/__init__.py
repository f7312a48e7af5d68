"""The paper's experiments as library functions; ``pipelines/`` holds their command lines."""
