"""The PMD motion-control protocol the Biclops speaks: its tables, the sans-IO codec and the serial link."""
