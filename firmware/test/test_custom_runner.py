"""PlatformIO custom test runner for firmware/test/test_core (plain C++ checks, no framework):
one test case per failed CHECK line, plus the summary line ("N checks, M failures")."""

import re

import click
from platformio.public import TestCase, TestCaseSource, TestRunnerBase, TestStatus


class CustomTestRunner(TestRunnerBase):
    FAIL_RE = re.compile(r"^FAIL (?P<file>[^:]+):(?P<line>\d+): (?P<expr>.*)$")
    SUMMARY_RE = re.compile(r"^(?P<checks>\d+) checks, (?P<failures>\d+) failures")

    def on_testing_line_output(self, line):
        click.echo(line, nl=False)
        line = line.strip()
        m = self.FAIL_RE.match(line)
        if m:
            self.test_suite.add_case(TestCase(name=m["expr"], status=TestStatus.FAILED,
                                              source=TestCaseSource(m["file"], int(m["line"]))))
            return
        m = self.SUMMARY_RE.match(line)
        if m:
            ok = int(m["failures"]) == 0
            self.test_suite.add_case(TestCase(name=f"tclcore ({m['checks']} checks)",
                                              status=TestStatus.PASSED if ok else TestStatus.FAILED))
            self.test_suite.on_finish()
