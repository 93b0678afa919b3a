"""Run report: self-contained HTML (no network), Markdown twin, defensive about missing keys."""
from __future__ import annotations

import base64
import re

import numpy as np
import pytest

from stsoslam_offline.errors import OutputError
from stsoslam_offline.plotting import plot_uncertainty
from stsoslam_offline.report import render_report, write_report


def full_run() -> dict:
    return {
        'tool': 'stsoslam-offline', 'version': '0.1.0', 'algorithm': 'stsoslam', 'particles': 30,
        'seed': 0, 'odometry_mode': 'raw',
        'input': {'path': '/data/panel7.bag', 'format': 'rosbag', 'scans': 13631, 'odometry': 26915,
                  'start_s': 1000.0, 'end_s': 3691.3, 'duration_s': 2691.3, 'path_length_m': 482.7,
                  'beams': 180, 'fov_deg': 180.0, 'reordered': 631,
                  'anomalies': ['odometry gap of 2.4 s at t=1234.5 s (panel7.bag: topic /odom #812)'],
                  'skipped_count': 2,
                  'skipped_first': [{'where': 'panel7.bag: topic /scan message #57',
                                     'reason': 'LaserScan has 0 ranges'},
                                    {'where': 'panel7.bag: topic /scan message #58',
                                     'reason': 'LaserScan has 0 ranges'}]},
        'config': {'filter': {'algorithm': 'stsoslam', 'num_particles': 30}, 'map': {'resolution_m': 0.05}},
        'counts': {'scans': 13631, 'updates': 2210, 'landmarks_line': 41, 'landmarks_point': 12},
        'timings_s': {'slam_s': 17.2, 'render_s': 3.1},
        'degenerate_stretches': [[1100.0, 1160.0], [2000.0, 2030.5]],
        'distance_checks': {
            'plan': 'panel7_plan.geojson', 'total': 3, 'found': 2, 'passed': 1, 'rmse_mm': 42.4,
            'mae_mm': 35.0, 'max_abs_error_mm': 60.0, 'mean_error_mm': 15.0, 'scale': 1.0012,
            'rmse_scale_removed_mm': 30.1,
            'checks': [
                {'name': 'A', 'surveyed_mm': 5500, 'measured_mm': 5510, 'error_mm': 10,
                 'found': True, 'passed': True, 'tolerance_mm': 50},
                {'name': 'B', 'surveyed_mm': 4200, 'measured_mm': 4260, 'error_mm': 60,
                 'found': True, 'passed': False, 'tolerance_mm': 50},
                {'name': 'C', 'surveyed_mm': 3100, 'measured_mm': None, 'error_mm': None,
                 'found': False, 'passed': False, 'tolerance_mm': 50}]},
        'relations': {'translational_m': {'mean': 0.081, 'std': 0.07, 'max': 0.9, 'n': 2900},
                      'rotational_deg': {'mean': 1.9, 'std': 2.1, 'max': 20.0, 'n': 2900},
                      'relations_used': 2900, 'relations_total': 2984, 'unmatched': 84,
                      'short': {'translational_m': {'mean': 0.05, 'std': 0.04},
                                'rotational_deg': {'mean': 1.2, 'std': 1.0}, 'relations_used': 2000}},
        'groundtruth': {'associated': 900, 'ate': {'translation_m': {'rmse': 0.31, 'mean': 0.27,
                                                                     'median': 0.25, 'max': 0.9}}},
    }


@pytest.fixture
def images(tmp_path):
    t = np.linspace(1000.0, 3691.3, 400)
    unc = plot_uncertainty(tmp_path / 'uncertainty.png', t, np.abs(np.sin(t / 300)) * 0.3,
                           t[::4], np.linspace(30, 5, 100), np.linspace(1, 3, 100),
                           [(1100.0, 1160.0), (2000.0, 2030.5)], num_particles=30)
    png = tmp_path / 'map.png'
    png.write_bytes(unc.read_bytes())                 # any PNG will do for the map slot
    return {'map': png, 'uncertainty': unc}


def test_html_is_self_contained_and_embeds_images(tmp_path, images):
    html_path, md_path = write_report(tmp_path, full_run(), images)
    page = html_path.read_text()
    # no external reference of any kind
    assert not re.search(r'(src|href)\s*=\s*["\']?\s*(https?:|//)', page, re.I)
    assert '<script' not in page.lower() and '<link' not in page.lower()
    assert '@import' not in page and 'url(' not in page
    srcs = re.findall(r'<img[^>]*src="([^"]+)"', page)
    assert len(srcs) == 2 and all(s.startswith('data:image/png;base64,') for s in srcs)
    decoded = {base64.b64decode(s.split(',', 1)[1]) for s in srcs}
    assert images['uncertainty'].read_bytes() in decoded
    # Markdown links the files beside it
    md = md_path.read_text()
    assert '](map.png)' in md and '](uncertainty.png)' in md
    assert [p.name for p in sorted(tmp_path.iterdir())] == \
        ['map.png', 'report.html', 'report.md', 'uncertainty.png']


def test_headline_comes_first_then_map_then_warnings_then_details(tmp_path, images):
    page, md = render_report(full_run(), images, tmp_path)
    for text in (page, md):
        order = [text.index(s) for s in ('How good is this map?', 'The map', 'Warnings',
                                         'Surveyed distance checks', 'Details')]
        assert order == sorted(order)
    head = md[:md.index('The map')]
    assert '1 / 3' in head and 'distance checks passed' in head          # headline numbers
    assert '42 mm' in head and '0.081 m' in head and '0.310 m' in head
    warn = md[md.index('Warnings'):md.index('Surveyed distance checks')]
    assert '2 stretch(es)' in warn and '1:30' in warn                  # 60 s + 30.5 s
    assert '1:40–2:40' in warn                                         # relative to start
    assert 'panel7.bag: topic /scan message #57' in warn and '2 bad record(s)' in warn
    assert 'odometry gap' in warn and '631 record(s)' in warn
    assert 'C: a wall was not found' in warn
    table = md[md.index('Surveyed distance checks'):md.index('Details')]
    assert re.search(r'\| B \| 4,200 \| 4,260 \| 60 \| 50 \| FAIL \|', table)
    assert re.search(r'\| C \| 3,100 \| not found \|', table)


def test_missing_sections_are_omitted_not_guessed(tmp_path):
    page, md = render_report({'input': {'path': 'x.clf', 'scans': 10}}, {}, tmp_path)
    assert 'No accuracy reference was given' in md
    for absent in ('Surveyed distance checks', 'Relations benchmark', 'Ground-truth', 'The map',
                   '<img', 'Timings'):
        assert absent not in page
    assert 'No warnings' in md
    page2, _ = render_report({}, {}, tmp_path)                           # nothing at all
    assert 'Map report' in page2
    # malformed values do not crash the report
    weird = {'input': {'duration_s': 'n/a', 'skipped_first': ['a.clf:3'], 'skipped_count': None},
             'distance_checks': {'checks': [{'name': 'A', 'surveyed_mm': 1000, 'measured_mm': 1003,
                                             'error_mm': 3, 'found': True, 'tolerance_mm': 10}]},
             'degenerate_stretches': [[5.0, 7.0], 'bad'], 'relations': {'translational_m': float('nan')}}
    page3, md3 = render_report(weird, {}, tmp_path)
    assert '1 / 1' in md3 and 'a.clf:3' in md3 and '1 stretch(es)' in md3


def test_report_escapes_text(tmp_path):
    run = {'input': {'path': '/logs/<b>evil</b>.clf', 'anomalies': ['<script>alert(1)</script>']}}
    page, _ = render_report(run, {}, tmp_path)
    assert '<script>' not in page and '&lt;script&gt;' in page


def test_unreadable_image_is_output_error_and_nothing_written(tmp_path):
    with pytest.raises(OutputError, match='missing.png'):
        write_report(tmp_path, full_run(), {'map': tmp_path / 'missing.png'})
    assert list(tmp_path.iterdir()) == []


def test_plot_uncertainty_writes_png_without_fading_panel(tmp_path):
    t = np.arange(50.0)
    out = plot_uncertainty(tmp_path / 'u.png', t, np.full(50, 0.1), t[::5], np.full(10, 20.0),
                           np.ones(10), [])
    assert out.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert [p.name for p in tmp_path.iterdir()] == ['u.png']


def test_unfilled_reader_metadata_falls_back_to_filter_counts(tmp_path):
    run = {'input': {'scans': 0, 'duration_s': 0.0, 'path_length_m': 0.0, 'start_s': None},
           'counts': {'scans': 402, 'landmarks': 24}, 'first_stamp_s': 1700000000.0,
           'degenerate_stretches': [[1700000035.2, 1700000039.2]]}
    _, md = render_report(run, {}, tmp_path)
    assert '| **402** | scans |' in md
    assert 'log duration' not in md and 'distance driven' not in md      # unknown, not "0"
    assert 'At 0:35–0:39' in md
    details = md[md.index('Input log'):]
    assert '| scans | 0 |' not in details and 'did not report its record counts' in details
