"""The ASFM model: pure numpy, no I/O, no clocks, no globals; batched over leading dimensions."""
