"""The README usage block works from a new shell: every command --help, empty environment."""
import pathlib
import re
import shlex
import subprocess

import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]


def usage_block():
    """Return the lines of the README's usage block (the one that sources the environment)."""
    blocks = re.findall(r'```bash\n(.*?)```', (REPO / 'README.md').read_text(), re.S)
    (block,) = [b for b in blocks if 'source install/setup.bash' in b]
    return [line.split('  #')[0].strip() for line in block.splitlines() if line.strip()]


def commands():
    """Return (label, the command's --help form) of every tool line of the block."""
    out = []
    for line in usage_block():
        words = shlex.split(line)
        if words[:3] == ['ros2', 'run', 'roll_forecaster']:
            # No ros2 CLI from PyPI: the path `ros2 run` resolves (get_package_prefix/lib/PKG).
            out.append((line, f'install/roll_forecaster/lib/roll_forecaster/{words[3]} --help'))
        elif words[:2] == ['python', '-m']:
            tool = words[2].split('.')[-1]
            sub = [words[3]] if tool == 'evaluate' and len(words) > 3 else []
            out.append((line, shlex.join(['python', '-m', words[2], *sub, '--help'])))
        elif words[0] == 'torchrun':
            # torchrun (from the pinned torch) is on PATH, and its -m module's --help works.
            module = words[words.index('-m') + 1]
            out.append((line, f'torchrun --help >/dev/null && python -m {module} --help'))
    return out


def test_the_block_sources_the_venv_and_the_install_first():
    lines = usage_block()
    assert lines[:2] == ['source .venv/bin/activate', 'source install/setup.bash']
    assert len(commands()) >= 10


@pytest.mark.parametrize('line, command', commands(), ids=[c[1] for c in commands()])
def test_a_readme_command_runs_from_an_empty_environment(line, command, tmp_path):
    sources = ' && '.join(usage_block()[:2])
    result = subprocess.run(
        ['env', '-i', f'HOME={tmp_path}', 'PATH=/usr/bin:/bin', 'bash', '--norc', '--noprofile',
         '-c', f'{sources} && {command}'],
        cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, f'{line}\n{command}\n{result.stderr[-2000:]}'
    assert result.stdout.startswith('usage:'), result.stdout[:500]


def readme_tools():
    """Return the tools the README says are console scripts."""
    text = ' '.join((REPO / 'README.md').read_text().split())
    sentence = text[text.index('Every tool is a console script'):]
    marker = '(`python -m roll_forecaster.<tool>`):'
    sentence = sentence[sentence.index(marker) + len(marker):]
    return re.findall(r'`(\w+)`', sentence[:sentence.index('.')])


@pytest.mark.parametrize('tool', readme_tools())
def test_every_tool_the_readme_names_resolves_as_ros2_run_would(tool, colcon_install):
    """get_package_prefix('roll_forecaster')/lib/roll_forecaster/<tool>, after colcon build."""
    executable = colcon_install['lib'] / tool
    assert executable.is_file(), f'the README names {tool}, but colcon installed no {executable}'
    result = subprocess.run([str(executable), '--help'], capture_output=True, text=True,
                            timeout=120, env=colcon_install['env'])
    assert result.returncode == 0 and result.stdout.startswith('usage:'), result.stderr
