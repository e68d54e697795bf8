//! Recordings as people write them (issue 31): the CSV conventions of numpy, pandas and
//! spreadsheets, column roles that are shown, set and warned about, and the CLI commands that
//! read local files (`model predict`, `align transform --input`) or print rows to stdout.
//! Each case runs the real binary against a real server.

mod common;

use common::{cli_args, download, json_of, mantra, spawn_app};
use serde_json::Value;
use std::path::Path;

/// Uploads `file` with `extra` flags and `--json`; returns the reply.
async fn upload(app: &common::TestApp, file: &Path, name: &str, extra: &[&str]) -> Value {
    let path = file.to_str().unwrap();
    let mut rest = vec!["dataset", "upload", path, "--name", name, "--json"];
    rest.extend_from_slice(extra);
    cli_json(app, &rest).await
}

/// Runs `mantra REST --server URL`, which must succeed, and parses its one JSON object.
async fn cli_json(app: &common::TestApp, rest: &[&str]) -> Value {
    json_of(&mantra(cli_args(&app.url, rest)).await)
}

/// `(name, role, joint_index)` of every column of an upload reply.
fn roles(reply: &Value) -> Vec<(String, String, Option<u64>)> {
    reply["columns"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            (
                c["name"].as_str().unwrap().to_owned(),
                c["role"].as_str().unwrap().to_owned(),
                c["joint_index"].as_u64(),
            )
        })
        .collect()
}

fn warnings(reply: &Value) -> Vec<String> {
    reply["warnings"]
        .as_array()
        .unwrap()
        .iter()
        .map(|w| w.as_str().unwrap().to_owned())
        .collect()
}

/// The stored values of a data set, row-major.
async fn stored_values(app: &common::TestApp, id: &str) -> Vec<f64> {
    let (_, bytes) = download(&mut app.datasets().await, id).await.unwrap();
    mantra::codec::decode_f64s(&bytes).unwrap()
}

const ROWS: [[f64; 3]; 3] = [[0.1, -1.5, 2.25], [0.2, 1e-300, -3.5], [0.3, 7.0, 0.125]];

fn flat() -> Vec<f64> {
    ROWS.iter().flatten().copied().collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_csv_files_numpy_pandas_and_spreadsheets_write_upload_with_their_roles() {
    let app = spawn_app().await;
    let dir = app.dir();
    let body = |sep: &str| -> String {
        ROWS.iter()
            .map(|r| {
                let cells: Vec<String> = r.iter().map(|v| format!("{v:e}")).collect();
                cells.join(sep) + "\n"
            })
            .collect()
    };
    let pandas_body: String = ROWS
        .iter()
        .enumerate()
        .map(|(i, r)| format!("{i},{},{},{}\n", r[0], r[1], r[2]))
        .collect();
    let cases: Vec<(&str, String, [&str; 3], usize)> = vec![
        // np.savetxt(path, a, delimiter=",", header="t,q1,q2"), with its footer comment.
        (
            "numpy.csv",
            format!("# t,q1,q2\n{}# end of file\n", body(",")),
            ["t", "q1", "q2"],
            0,
        ),
        // df.to_csv(path) keeps the index as an unnamed first column.
        (
            "pandas.csv",
            format!(",t,q1,q2\n{pandas_body}"),
            ["t", "q1", "q2"],
            1,
        ),
        (
            "tabs.tsv",
            format!("time\tQ1\tQ2\n{}", body("\t")),
            ["time", "Q1", "Q2"],
            0,
        ),
        (
            "excel.csv",
            format!(
                "\u{feff}Timestamp;q_1;q_2\r\n{}",
                body(";").replace('\n', "\r\n")
            ),
            ["Timestamp", "q_1", "q_2"],
            0,
        ),
        (
            "spaces.txt",
            format!(
                "stamp   joint_position_1  joint_position_2\n{}",
                body("   ")
            ),
            ["stamp", "joint_position_1", "joint_position_2"],
            0,
        ),
    ];
    for (file, text, names, expected_warnings) in cases {
        let path = dir.join(file);
        std::fs::write(&path, text).unwrap();
        let reply = upload(&app, &path, file, &[]).await;
        let got = roles(&reply);
        assert_eq!(
            got,
            vec![
                (names[0].to_owned(), "time".to_owned(), None),
                (names[1].to_owned(), "joint_position".to_owned(), Some(1)),
                (names[2].to_owned(), "joint_position".to_owned(), Some(2)),
            ],
            "{file}"
        );
        let w = warnings(&reply);
        assert_eq!(w.len(), expected_warnings, "{file}: {w:?}");
        if expected_warnings == 1 {
            assert!(w[0].contains("dropped the unnamed first column"), "{w:?}");
        }
        let id = reply["id"].as_str().unwrap();
        assert_eq!(stored_values(&app, id).await, flat(), "{file}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn guessed_and_missing_roles_are_warned_about_on_stderr_and_in_json() {
    let app = spawn_app().await;
    let dir = app.dir();
    let path = dir.join("zero_based.csv");
    std::fs::write(&path, "t,q0,q1,q3,tau0,tau1,tau2\n0,1,2,3,4,5,6\n").unwrap();
    let reply = upload(&app, &path, "zero", &[]).await;
    let q: Vec<Option<u64>> = roles(&reply)[1..4].iter().map(|r| r.2).collect();
    assert_eq!(q, vec![Some(1), Some(2), Some(4)]);
    let w = warnings(&reply).join("\n");
    for expected in [
        "joint_position columns q0..q3 are numbered from 0; read as joints 1..4",
        "joint_torque columns tau0..tau2 are numbered from 0",
        "joint_position columns cover joints up to 4 but miss joint(s) 3",
    ] {
        assert!(w.contains(expected), "{expected} in {w}");
    }

    // Human output: every column's role on stdout, the warnings on stderr.
    let none = dir.join("none.csv");
    std::fs::write(&none, "time,angle_a,angle_b\n0,1,2\n").unwrap();
    let out = mantra(cli_args(
        &app.url,
        &[
            "dataset",
            "upload",
            none.to_str().unwrap(),
            "--name",
            "plain",
        ],
    ))
    .await;
    assert!(out.status.success());
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stdout.contains("columns:     time (1): time"), "{stdout}");
    assert!(stdout.contains("other (2): angle_a, angle_b"), "{stdout}");
    assert!(
        stderr.contains("warning: no column is a joint position"),
        "{stderr}"
    );
    // `dataset show` prints the roles too.
    let id = stdout
        .lines()
        .find_map(|l| l.strip_prefix("id:"))
        .unwrap()
        .trim()
        .to_owned();
    let show = mantra(cli_args(&app.url, &["dataset", "show", &id])).await;
    assert!(String::from_utf8_lossy(&show.stdout).contains("other (2): angle_a, angle_b"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn roles_set_on_the_command_line_or_in_a_file_win_over_the_names() {
    let app = spawn_app().await;
    let dir = app.dir();
    let path = dir.join("angles.csv");
    std::fs::write(&path, "clock,angle_a,angle_b,q1\n0,1,2,3\n").unwrap();
    let reply = upload(
        &app,
        &path,
        "by-flag",
        &[
            "--roles",
            "clock=time,angle_a=q:1,angle_b=joint_position:2,q1=other",
        ],
    )
    .await;
    assert_eq!(
        roles(&reply),
        vec![
            ("clock".into(), "time".into(), None),
            ("angle_a".into(), "joint_position".into(), Some(1)),
            ("angle_b".into(), "joint_position".into(), Some(2)),
            ("q1".into(), "other".into(), None),
        ]
    );
    assert!(warnings(&reply).is_empty(), "{:?}", warnings(&reply));

    let map = dir.join("roles.txt");
    std::fs::write(
        &map,
        "# the arm's logger\nclock=time\nangle_a=q:1, angle_b=q:2\n",
    )
    .unwrap();
    let reply = upload(
        &app,
        &path,
        "by-file",
        &["--roles-file", map.to_str().unwrap()],
    )
    .await;
    assert_eq!(
        roles(&reply)[2],
        ("angle_b".into(), "joint_position".into(), Some(2))
    );
    // q1 is not named in the file, and angle_a already is joint 1.
    assert!(
        warnings(&reply)
            .iter()
            .any(|w| w
                .contains("'q1' would be joint 1's joint_position, which 'angle_a' already is")),
        "{:?}",
        warnings(&reply)
    );

    for (flag, expected) in [
        ("nope=q:1", "--roles names 'nope', which is not a column"),
        ("clock=speed", "unknown role 'speed'"),
        ("clock=time:2", "only joint roles take a joint number"),
        ("angle_a=q:0", "the joint number must be an integer ≥ 1"),
        ("angle_a", "write NAME=ROLE"),
    ] {
        let out = mantra(cli_args(
            &app.url,
            &[
                "dataset",
                "upload",
                path.to_str().unwrap(),
                "--name",
                "bad",
                "--roles",
                flag,
            ],
        ))
        .await;
        assert!(!out.status.success(), "{flag}");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains(expected), "{flag}: {stderr}");
    }
    let list = cli_json(&app, &["dataset", "list", "--json"]).await;
    assert_eq!(list["datasets"].as_array().unwrap().len(), 2);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_given_delimiter_overrides_the_detected_one() {
    let app = spawn_app().await;
    let path = app.dir().join("odd.tsv");
    // One tab and one comma: detection picks the comma (ties go to the comma).
    std::fs::write(&path, "q1\tq2,b\n1\t2\n").unwrap();
    let out = mantra(cli_args(
        &app.url,
        &["dataset", "upload", path.to_str().unwrap(), "--name", "x"],
    ))
    .await;
    assert!(!out.status.success());
    let reply = upload(&app, &path, "tabbed", &["--delimiter", "tab"]).await;
    let names: Vec<String> = roles(&reply).into_iter().map(|r| r.0).collect();
    assert_eq!(names, vec!["q1", "q2,b"]);
}

/// A little-endian float64 .npy file of `rows`.
fn write_npy(path: &Path, rows: &[Vec<f64>]) {
    let cols = rows[0].len();
    let mut header = format!(
        "{{'descr': '<f8', 'fortran_order': False, 'shape': ({}, {cols}), }}",
        rows.len()
    );
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for v in rows.iter().flatten() {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(path, bytes).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn transform_prints_rows_it_would_drop_and_npy_inputs_take_the_names_they_are_fed_to() {
    use mantra::align::synthetic::{LatentLinear, LatentLinearSpec};
    let app = spawn_app().await;
    let dir = app.dir();
    let (s, t) = LatentLinear::new(LatentLinearSpec {
        rows: 200,
        source_cols: 3,
        target_cols: 2,
        latent_dim: 2,
        noise_sd: 0.001,
        offset: 1.0,
        seed: 5,
    })
    .generate();
    let s_rows: Vec<Vec<f64>> = s.chunks(3).map(<[f64]>::to_vec).collect();
    let t_rows: Vec<Vec<f64>> = t.chunks(2).map(<[f64]>::to_vec).collect();
    common::write_csv(&dir.join("s.csv"), &["q1", "q2", "q3"], &s_rows);
    common::write_csv(&dir.join("t.csv"), &["q1", "q2"], &t_rows);
    let source = upload(&app, &dir.join("s.csv"), "s", &[]).await;
    let target = upload(&app, &dir.join("t.csv"), "t", &[]).await;
    let (sid, tid) = (
        source["id"].as_str().unwrap(),
        target["id"].as_str().unwrap(),
    );
    let fit = cli_json(
        &app,
        &[
            "align",
            "fit",
            "--source",
            sid,
            "--target",
            tid,
            "--method",
            "direct",
            "--latent-dim",
            "2",
            "--json",
        ],
    )
    .await;
    let al = fit["id"].as_str().unwrap();

    // Neither -o nor --store-as: the rows are CSV on stdout, the summary on stderr.
    let out = mantra(cli_args(
        &app.url,
        &["align", "transform", al, "--dataset", sid],
    ))
    .await;
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8(out.stdout).unwrap();
    let mut lines = stdout.lines();
    assert_eq!(lines.next(), Some("q1,q2"));
    let printed: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(printed.len(), 200);
    assert!(String::from_utf8_lossy(&out.stderr).contains("transferred 200 rows × 2 columns"));
    let refused = mantra(cli_args(
        &app.url,
        &["align", "transform", al, "--dataset", sid, "--json"],
    ))
    .await;
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("give -o a file or --store-as"));

    // The same rows from a local .npy file, named by the alignment's source columns, equal
    // the stored data set's transfer to the bit; --columns reorders a file's columns.
    let npy = dir.join("s.npy");
    write_npy(&npy, &s_rows);
    let from_file = dir.join("from_file.csv");
    cli_json(
        &app,
        &[
            "align",
            "transform",
            al,
            "--input",
            npy.to_str().unwrap(),
            "-o",
            from_file.to_str().unwrap(),
            "--json",
        ],
    )
    .await;
    assert_eq!(common::read_csv(&from_file).1, printed);
    let reordered: Vec<Vec<f64>> = s_rows.iter().map(|r| vec![r[2], r[0], r[1]]).collect();
    write_npy(&npy, &reordered);
    let again = dir.join("again.csv");
    cli_json(
        &app,
        &[
            "align",
            "transform",
            al,
            "--input",
            npy.to_str().unwrap(),
            "--columns",
            "q3,q1,q2",
            "-o",
            again.to_str().unwrap(),
            "--json",
        ],
    )
    .await;
    assert_eq!(common::read_csv(&again).1, printed);

    // model predict with a .npy input and no --columns: the model's inputs, in order.
    let hyper = dir.join("hyper.json");
    std::fs::write(
        &hyper,
        r#"{"length_scales": [1.0, 1.0], "signal_variance": 1.0, "noise_variance": 1e-4}"#,
    )
    .unwrap();
    let model = cli_json(
        &app,
        &[
            "model",
            "train",
            "--dataset",
            sid,
            "--inputs",
            "q1,q2",
            "--outputs",
            "q3",
            "--kind",
            "exact",
            "--hyper",
            hyper.to_str().unwrap(),
            "--json",
        ],
    )
    .await;
    let mid = model["id"].as_str().unwrap();
    let two: Vec<Vec<f64>> = s_rows.iter().map(|r| vec![r[0], r[1]]).collect();
    write_npy(&npy, &two);
    let by_npy = dir.join("by_npy.csv");
    let by_csv = dir.join("by_csv.csv");
    for (input, output) in [
        (npy.as_path(), &by_npy),
        (dir.join("s.csv").as_path(), &by_csv),
    ] {
        cli_json(
            &app,
            &[
                "model",
                "predict",
                mid,
                "--input",
                input.to_str().unwrap(),
                "-o",
                output.to_str().unwrap(),
                "--json",
            ],
        )
        .await;
    }
    assert_eq!(common::read_csv(&by_npy), common::read_csv(&by_csv));
}
