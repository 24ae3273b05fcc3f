"""kprlang: the .kpr knowledge language of Knowledge-based Policy Recycling and its compiler.

``compile_file(path)`` reads, parses, checks and lowers a file into a `kprlang.ir.Program`. Nothing in
this package imports torch; the `runtime` package consumes the Program.
"""

from kprlang.compiler import Compiled, compile_file, compile_text

__all__ = ["Compiled", "compile_file", "compile_text"]
