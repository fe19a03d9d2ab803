"""The benchmarks (``skipvla bench NAME``): one module each, with ``main(argv)``, printing one JSON line last."""

import argparse


def positive(kind):
    """An argparse type: ``kind`` (int or float) above zero (a count or a rate of zero divides by it)."""
    def parse(text: str):
        value = kind(text)
        if not value > 0:
            raise argparse.ArgumentTypeError(f"{text}: must be above 0")
        return value
    return parse
