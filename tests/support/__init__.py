"""What the test files share: run helpers (:mod:`tests.support.runs`) and the
session fixtures over them (:mod:`tests.support.fixtures`, registered by
``tests/conftest.py``). Test files import from here, never from each other."""
