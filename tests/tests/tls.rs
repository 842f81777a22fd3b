//! Transport security end to end: the real server with TLS and mutual TLS, certificates made
//! here for the test, called by the client library and by `graspctl`.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::{Server, bin_dir, pin_cloud, plan_request};
use grasp_client::{ClientConfig, ClientError, ClientTls, GraspClient};
use rcgen::{BasicConstraints, CertificateParams, IsCa, Issuer, KeyPair};

/// A CA and the PEM files of certificates it signed, in a fresh directory.
struct Pki {
    dir: PathBuf,
    ca: Issuer<'static, KeyPair>,
}

impl Pki {
    fn new(name: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("grasp-tls-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let mut params = CertificateParams::new(Vec::<String>::new()).expect("CA params");
        params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        params
            .distinguished_name
            .push(rcgen::DnType::CommonName, format!("{name} test CA"));
        let key = KeyPair::generate().expect("CA key");
        let cert = params.self_signed(&key).expect("CA certificate");
        std::fs::write(dir.join("ca.pem"), cert.pem()).expect("write CA");
        Self {
            dir,
            ca: Issuer::new(params, key),
        }
    }

    /// Writes `<stem>.pem` and `<stem>.key` for a leaf certificate naming `names`.
    fn leaf(&self, stem: &str, names: &[&str]) -> (PathBuf, PathBuf) {
        let params =
            CertificateParams::new(names.iter().map(|n| (*n).to_owned()).collect::<Vec<_>>())
                .expect("leaf params");
        let key = KeyPair::generate().expect("leaf key");
        let cert = params.signed_by(&key, &self.ca).expect("leaf certificate");
        let (c, k) = (
            self.dir.join(format!("{stem}.pem")),
            self.dir.join(format!("{stem}.key")),
        );
        std::fs::write(&c, cert.pem()).expect("write cert");
        std::fs::write(&k, key.serialize_pem()).expect("write key");
        (c, k)
    }

    fn ca_pem(&self) -> PathBuf {
        self.dir.join("ca.pem")
    }
}

impl Drop for Pki {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn path(p: &Path) -> &str {
    p.to_str().expect("utf-8 temp path")
}

async fn connect(server: &Server, tls: Option<ClientTls>) -> Result<GraspClient, ClientError> {
    GraspClient::connect(&ClientConfig {
        endpoints: vec![server.grpc.to_string()],
        attempts: 1,
        tls,
        ..ClientConfig::default()
    })
    .await
}

async fn plans(client: &GraspClient) -> Result<usize, ClientError> {
    client
        .plan(plan_request(&pin_cloud(), 1, 50, 0))
        .await
        .map(|r| r.grasps.len())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_serves_clients_that_trust_its_ca_and_refuses_plain_ones() {
    let pki = Pki::new("server");
    let (cert, key) = pki.leaf("server", &["localhost", "127.0.0.1"]);
    let server = Server::start(&["--tls-cert", path(&cert), "--tls-key", path(&key)]);

    let trusting = ClientTls::from_files(&pki.ca_pem(), None, None).expect("CA file");
    let client = connect(&server, Some(trusting)).await.expect("TLS connect");
    assert!(plans(&client).await.expect("a plan over TLS") > 0);

    // A client speaking plain HTTP/2 to the TLS port gets no service.
    let plain = connect(&server, None).await;
    assert!(
        plain.is_err() || plans(&plain.expect("connected")).await.is_err(),
        "plain HTTP/2 was served on a TLS port"
    );

    // A client trusting another CA refuses the server's certificate.
    let other = Pki::new("other");
    let stranger = ClientTls::from_files(&other.ca_pem(), None, None).expect("CA file");
    match connect(&server, Some(stranger)).await {
        Err(ClientError::Unreachable { last, .. }) => {
            assert!(last.to_lowercase().contains("certificate"), "{last}");
        }
        other => panic!("a server certificate from an unknown CA was accepted: {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mutual_tls_refuses_a_client_without_a_valid_certificate() {
    let pki = Pki::new("mtls");
    let (cert, key) = pki.leaf("server", &["localhost", "127.0.0.1"]);
    let (client_cert, client_key) = pki.leaf("cell-7", &["cell-7.robots.local"]);
    let ca = pki.ca_pem();
    let server = Server::start(&[
        "--tls-cert",
        path(&cert),
        "--tls-key",
        path(&key),
        "--tls-client-ca",
        path(&ca),
    ]);

    let with_cert =
        ClientTls::from_files(&ca, Some(&client_cert), Some(&client_key)).expect("client files");
    let client = connect(&server, Some(with_cert))
        .await
        .expect("mutual TLS connect");
    assert!(plans(&client).await.expect("a plan over mutual TLS") > 0);

    // No client certificate: the handshake (or the first call) is refused.
    let without = ClientTls::from_files(&ca, None, None).expect("CA file");
    let refused = match connect(&server, Some(without)).await {
        Err(_) => true,
        Ok(c) => plans(&c).await.is_err(),
    };
    assert!(refused, "a client without a certificate was served");

    // A certificate signed by another CA is refused too.
    let other = Pki::new("rogue");
    let (rogue_cert, rogue_key) = other.leaf("rogue", &["rogue.local"]);
    let rogue = ClientTls::from_files(&ca, Some(&rogue_cert), Some(&rogue_key)).expect("files");
    let refused = match connect(&server, Some(rogue)).await {
        Err(_) => true,
        Ok(c) => plans(&c).await.is_err(),
    };
    assert!(
        refused,
        "a client certificate from an unknown CA was served"
    );

    // graspctl speaks mutual TLS from its flags.
    let out = Command::new(bin_dir().join("graspctl"))
        .args([
            "--endpoint",
            &server.grpc.to_string(),
            "--tls-ca",
            path(&ca),
            "--tls-cert",
            path(&client_cert),
            "--tls-key",
            path(&client_key),
            "health",
        ])
        .output()
        .expect("running graspctl");
    assert!(
        out.status.success(),
        "graspctl over mutual TLS: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("SERVING"),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
}

#[test]
fn a_server_refuses_to_start_on_an_unreadable_or_unpaired_key() {
    let pki = Pki::new("startup");
    let (cert, _) = pki.leaf("server", &["localhost"]);
    let run = |args: &[&str]| {
        Command::new(bin_dir().join("grasp-server"))
            .args(["--listen", "127.0.0.1:0", "--metrics-listen", "127.0.0.1:0"])
            .args(args)
            .output()
            .expect("running grasp-server")
    };
    let out = run(&["--tls-cert", path(&cert)]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("--tls-key"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let missing = pki.dir.join("missing.key");
    let out = run(&["--tls-cert", path(&cert), "--tls-key", path(&missing)]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("--tls-key") && stderr.contains("missing.key"),
        "{stderr}"
    );
}
