"""Dr.Jit 1.5, LLVM: a symbolic `if` inside a symbolic loop, whose branches each run a loop
and return a literal that constant folding produced (popcnt of a literal), aborts in
jit_llvm_compile ("Instruction does not dominate all uses!"): the literal is emitted inside
one branch and used after the merge."""
import drjit as dr
from drjit.llvm import UInt32


@dr.syntax
def body(todo):
    acc = dr.zeros(UInt32, dr.width(todo))
    t = UInt32(todo)
    while t != 0:
        t = t & (t - 1)
        acc += 1
    return acc, dr.popcnt(todo)       # todo is a literal: this folds to the literal 8


@dr.syntax
def kernel(n):
    i = dr.arange(UInt32, n)
    count = dr.zeros(UInt32, n)
    k = UInt32(0)
    while k < 3:
        todo = dr.full(UInt32, 0xFF, n)
        if (i & 1) == 0:
            acc, pc = body(todo)
        else:
            acc, pc = body(todo)
        count = count + pc + acc
        k += 1
    return count


print(kernel(64))                     # expected [48, 48, ...]
