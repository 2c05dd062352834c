"""Python-side tooling for semshare.

`semshare_train.fixtures` generates the golden fixtures that the Rust parity
tests (service/tests/fixtures/lraspp) compare the Rust LR-ASPP model against.
"""

__all__ = ["fixtures"]
