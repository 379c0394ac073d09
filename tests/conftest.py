import pytest
import torch

# Tests are small: two threads match the 2-core CI machine and avoid oversubscription.
torch.set_num_threads(2)


@pytest.fixture
def call_main(capsys):
    """call_main(main, *argv) -> (exit status, stdout, stderr): a command line's main() run in this process,
    ending as the command line would (argparse errors leave main through sys.exit(2))."""
    def call(main, *argv):
        capsys.readouterr()
        try:
            rc = main(list(argv))
        except SystemExit as e:
            rc = e.code
        out, err = capsys.readouterr()
        return rc, out, err
    return call
