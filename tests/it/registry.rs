//! The model registry: one per process, least recently used evicted first within its memory
//! bound, each policy's batcher kept with it and dropped with it.

use std::sync::Arc;

use cptrl::jobs::Library;
use cptrl::policy::build::HeadStyle;
use cptrl::serving::batch::Batcher;
use cptrl::store::Store;

use crate::fixtures::{Naming, tiny_model};
use crate::service::scratch;

#[test]
fn the_registry_evicts_the_least_recently_used_and_drops_a_forgotten_policys_batcher() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let dir = scratch("registry");
        let store = Store::open(&dir.join("cptrl.db")).await.unwrap();
        let files: Vec<Vec<u8>> = (0..3)
            .map(|k| tiny_model(40 + k, Naming::Cptrl, HeadStyle::Gemm))
            .collect();
        // Room for two of them (each is taken to hold 3× its file).
        let one = 3 * files.iter().map(Vec::len).max().unwrap();
        let library = Library::new(store, Default::default(), 2 * one + one / 2);
        let mut ids = vec![];
        for (k, f) in files.iter().enumerate() {
            ids.push(
                library
                    .import(f.clone(), &format!("p{k}"), None)
                    .await
                    .unwrap()
                    .0
                    .id,
            );
        }
        let sorted = |mut v: Vec<String>| {
            v.sort();
            v
        };
        assert_eq!(
            library.loaded().0,
            sorted(vec![ids[1].clone(), ids[2].clone()])
        );
        // Using p1 makes p2 the oldest: loading p0 again evicts p2, not p1.
        library.get(&ids[1]).await.unwrap();
        library.get(&ids[0]).await.unwrap();
        let (loaded, bytes) = library.loaded();
        assert_eq!(loaded, sorted(vec![ids[0].clone(), ids[1].clone()]));
        assert!(bytes <= 2 * one + one / 2, "{bytes}");

        // One batcher per loaded policy, dropped with it.
        let p1 = library.get(&ids[1]).await.unwrap();
        let make = || Batcher::new(Arc::clone(&p1.engine), Default::default(), |_| {});
        let b = library.batcher(&p1, make);
        assert!(Arc::ptr_eq(&b, &library.batcher(&p1, make)));
        let weak = Arc::downgrade(&b);
        drop(b);
        assert!(weak.upgrade().is_some(), "the registry keeps it");
        library.forget(&ids[1]);
        assert!(
            weak.upgrade().is_none(),
            "forgetting the policy drops its batcher"
        );
        assert_eq!(library.loaded().0, vec![ids[0].clone()]);
    });
}
