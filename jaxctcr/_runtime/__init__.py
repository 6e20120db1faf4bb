"""Process-level machinery: BLAS threads, the compile cache, batching, progress, memo, configuration."""
