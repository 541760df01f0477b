"""Central finite differences for the gradient checks (float64)."""


def central(f, x, h):
    """(f(x + h) - f(x - h)) / 2h for a scalar function of a scalar."""
    return (float(f(x + h)) - float(f(x - h))) / (2.0 * h)


def assert_matches_fd(grad, f, x, rel=1e-6, rtol=1e-5, floor=1e-6, label=""):
    """`grad` (from AD) equals the central difference of `f` at `x` (step rel·max(1, |x|));
    the derivative must not vanish, so the check is not vacuous."""
    x = float(x)
    fd = central(f, x, rel * max(1.0, abs(x)))
    assert abs(fd) > floor, f"{label}: derivative {fd} too small to check"
    assert abs(float(grad) - fd) <= rtol * abs(fd), f"{label}: AD {float(grad)!r} vs FD {fd!r}"
